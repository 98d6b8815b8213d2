"""Times CLIP crop embedding (ViT-B-32, random weights) on CPU. Prints a table, writes JSON.

* crops/s for batch sizes 1 (one crop per forward pass) vs 32 / 64, preprocessing included;
* the embed stage on the tiny synthetic scene's GT instances (best view, and top-5 × 3 levels).

    .venv/bin/python benchmarks/bench_embed.py [--crops 128] [--batch 1 32 64] [--threads 0]
        [--out benchmarks/results/bench_embed.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from ovmap.data.synthetic.dataset import make_synthetic_scene
from ovmap.data.types import ListFrameSource, Scene
from ovmap.embed.clip import load_open_clip
from ovmap.embed.stage import EmbedStage
from ovmap.map import InstanceMap


def _gt_map(scene: Scene) -> InstanceMap:
    ids = torch.unique(scene.gt.instance_ids)
    counts = torch.tensor(
        [
            [int((scene.frames[t].instance_ids == g).sum()) for t in range(len(scene.frames))]
            for g in ids.tolist()
        ]
    )
    return InstanceMap(
        scene.name,
        scene.points,
        scene.colors,
        torch.searchsorted(ids, scene.gt.instance_ids),
        torch.ones(len(ids)),
        best_view=counts.argmax(1),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=int, default=128)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 32, 64])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--out", default="benchmarks/results/bench_embed.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    enc = load_open_clip("ViT-B-32", pretrained=None)
    g = torch.Generator().manual_seed(0)
    crops = [
        torch.randint(0, 256, (int(h), int(w), 3), generator=g, dtype=torch.uint8)
        for h, w in torch.randint(20, 200, (args.crops, 2), generator=g)
    ]
    rows = []
    for b in args.batch:
        stage = EmbedStage(enc, batch_size=b)
        stage.encode_crops(crops[: min(b, 4)])  # warm-up
        t0 = time.perf_counter()
        stage.encode_crops(crops)
        dt = time.perf_counter() - t0
        rows.append({"batch_size": b, "crops": len(crops), "s": dt, "crops_per_s": len(crops) / dt})
    scene = make_synthetic_scene("tiny", seed=0)
    scene = Scene(
        scene.name,
        scene.points,
        scene.colors,
        scene.faces,
        ListFrameSource([scene.frames[i] for i in range(len(scene.frames))]),
        scene.gt,
    )
    imap = _gt_map(scene)
    stages = []
    for name, stage in [
        ("best, 1 level", EmbedStage(enc, views="best", levels=1)),
        ("topk 5, 3 levels", EmbedStage(enc, views="topk", top_k=5, levels=3)),
    ]:
        t0 = time.perf_counter()
        n = len(stage.crops(imap, scene).crops)
        t_crops = time.perf_counter() - t0
        t0 = time.perf_counter()
        stage(imap, scene)
        stages.append(
            {
                "policy": name,
                "instances": imap.num_instances,
                "crops": n,
                "crop_s": t_crops,
                "total_s": time.perf_counter() - t0,
            }
        )
    print(f"ViT-B-32 random weights, CPU, {torch.get_num_threads()} threads")
    print(f"{'batch':>6} {'crops':>6} {'s':>8} {'crops/s':>9}")
    for r in rows:
        print(f"{r['batch_size']:>6} {r['crops']:>6} {r['s']:>8.2f} {r['crops_per_s']:>9.1f}")
    print(f"\ntiny scene ({imap.num_instances} GT instances, frames in memory)")
    print(f"{'policy':>18} {'crops':>6} {'views+crops s':>14} {'total s':>8}")
    for s in stages:
        print(f"{s['policy']:>18} {s['crops']:>6} {s['crop_s']:>14.2f} {s['total_s']:>8.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "model": "ViT-B-32",
                "weights": "random",
                "device": "cpu",
                "threads": torch.get_num_threads(),
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
                "batch": rows,
                "tiny_scene": stages,
            },
            indent=2,
        )
    )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
