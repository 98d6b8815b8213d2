"""Times CLIP feature extraction (ViT-B-32, random weights) on CPU. Prints tables, writes JSON.

* crops/s for batch sizes 1 (one crop per forward pass) vs 32 / 64 on random crops,
  preprocessing included;
* feature extraction of a whole scene: the OV-MAP map of the synthetic ``--preset`` scene
  (``scannet``: 147k vertices, 300 frames at 640×480; masks simulated) embedded with the paper's
  policy (best view, 1 level) and the released code's (top-5 views × 3 levels), each at batch
  size 1 and ``--scene-batch`` (and that batch with ``--workers`` preprocessing threads): view
  selection + crops, encoding, total, crops/s, and the memory of the crops held before
  encoding (as held, shrunk to the model input as they are cut, and as whole boxes would be).
  Frames are held in memory so that the synthetic renderer's time is not counted as extraction
  time. ``--colour-scale 2`` makes the colour images 1280×960 (ScanNet's are 1296×968).

    .venv/bin/python benchmarks/bench_embed.py [--preset scannet] [--crops 128] [--batch 1 32 64]
        [--scene-batch 64] [--workers 2] [--threads 0] [--device cpu] [--colour-scale 1]
        [--out benchmarks/results/bench_embed.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import ListFrameSource, Scene
from ovmap.embed.clip import load_open_clip
from ovmap.embed.stage import EmbedStage
from ovmap.map import InstanceMap
from ovmap.synthetic.dataset import make_synthetic_scene
from ovmap.testing.scenes import upscale_color

MB = 2**20


def _ovmap_map(
    preset: str, device: str, colour_scale: int
) -> tuple[InstanceMap, Scene, float, float]:
    """(map, scene with frames in memory, seconds to read the frames, seconds of the pipeline)."""
    scene = make_synthetic_scene(preset, seed=0)
    t0 = time.perf_counter()
    frames = [scene.frames[i] for i in range(len(scene.frames))]
    t_read = time.perf_counter() - t0
    held = Scene(
        scene.name, scene.points, scene.colors, scene.faces, ListFrameSource(frames), scene.gt
    )
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config", ["experiment=ovmap_paper", f"dataset.preset={preset}", f"device={device}"]
        )
    t0 = time.perf_counter()
    imap = instantiate(cfg.pipeline).run(held, instantiate(cfg.segmenter))
    t_map = time.perf_counter() - t0
    # What an embedder sees of a real scan: colour, depth, camera (no GT instance images).
    for i, f in enumerate(frames):
        frames[i] = type(f)(f.rgb, f.depth, f.K, f.cam_to_world, f.index, f.name, f.rgb_K)
    if colour_scale > 1:
        held = upscale_color(held, colour_scale)
    return imap, held, t_read, t_map


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=int, default=128)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 32, 64])
    ap.add_argument("--preset", default="scannet", help="synthetic preset of the scene rows")
    ap.add_argument("--scene-batch", type=int, default=64, help="embed batch of the scene rows")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--device", default="cpu", help="where CLIP runs: cpu, cuda, cuda:<i>")
    ap.add_argument(
        "--workers", type=int, nargs="*", default=[2], help="preprocess_workers of extra rows"
    )
    ap.add_argument(
        "--colour-scale", type=int, default=1, help="colour images this many times larger"
    )
    ap.add_argument("--out", default="benchmarks/results/bench_embed.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    enc = load_open_clip("ViT-B-32", pretrained=None, device=args.device)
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
    imap, scene, t_read, t_map = _ovmap_map(args.preset, args.device, args.colour_scale)
    stages = []
    for policy, kw in [
        # the points' box: the frames here carry no GT images, so the simulated masks cannot be redone
        ("best, 1 level", dict(views="best", levels=1, crop="points")),
        ("topk 5, 3 levels", dict(views="topk", top_k=5, levels=3)),
    ]:
        runs = [(1, 0), (args.scene_batch, 0)] + [(args.scene_batch, w) for w in args.workers]
        for b, workers in runs:
            stage = EmbedStage(enc, batch_size=b, preprocess_workers=workers, **kw)
            t0 = time.perf_counter()
            vc = stage.crops(imap, scene)
            t_crops = time.perf_counter() - t0
            crops = vc.crops
            held_mb = sum(c.numel() for c in crops) / MB
            box = vc.boxes
            whole_mb = float(((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]) * 3).sum()) / MB
            t0 = time.perf_counter()
            stage.encode_crops(crops)
            t_enc = time.perf_counter() - t0
            t0 = time.perf_counter()
            feats = stage(imap, scene)  # the stage as the job runs it: views, crops, encode
            t_total = time.perf_counter() - t0
            stages.append(
                {
                    "policy": policy,
                    "batch_size": b,
                    "preprocess_workers": workers,
                    "instances": imap.num_instances,
                    "with_feature": int((feats.norm(dim=1) > 0).sum()),
                    "crops": len(crops),
                    "held_crops_mb": held_mb,
                    "whole_crops_mb": whole_mb,
                    "views_crops_s": t_crops,
                    "encode_s": t_enc,
                    "crops_per_s": len(crops) / t_enc if t_enc > 0 else float("nan"),
                    "total_s": t_total,
                }
            )
    where = (
        str(enc.device) if enc.device.type != "cpu" else f"CPU, {torch.get_num_threads()} threads"
    )
    print(f"ViT-B-32 random weights, {where}")
    print(f"{'batch':>6} {'crops':>6} {'s':>8} {'crops/s':>9}")
    for r in rows:
        print(f"{r['batch_size']:>6} {r['crops']:>6} {r['s']:>8.2f} {r['crops_per_s']:>9.1f}")
    n_frames = len(scene.frames)
    hc, wc = scene.frames[0].rgb.shape[:2]
    print(
        f"\nfeature extraction, {scene.name}: {scene.num_points} points, {n_frames} frames "
        f"({wc}×{hc} colour) "
        f"(read in {t_read:.1f} s, held in memory), OV-MAP map with {imap.num_instances} "
        f"instances in {t_map:.1f} s"
    )
    print(
        f"{'policy':>18} {'batch':>6} {'workers':>7} {'crops':>6} {'held MB':>8} {'whole MB':>9} "
        f"{'views+crops s':>14} {'encode s':>9} {'crops/s':>8} {'total s':>8}"
    )
    for s in stages:
        print(
            f"{s['policy']:>18} {s['batch_size']:>6} {s['preprocess_workers']:>7} {s['crops']:>6} "
            f"{s['held_crops_mb']:>8.1f} {s['whole_crops_mb']:>9.1f} {s['views_crops_s']:>14.2f} "
            f"{s['encode_s']:>9.2f} {s['crops_per_s']:>8.1f} {s['total_s']:>8.2f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "model": "ViT-B-32",
                "weights": "random",
                "device": str(enc.device),
                "threads": torch.get_num_threads(),
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
                "batch": rows,
                "scene": {
                    "preset": args.preset,
                    "name": scene.name,
                    "points": scene.num_points,
                    "frames": n_frames,
                    "colour": [int(hc), int(wc)],
                    "frames_read_s": t_read,
                    "map_s": t_map,
                    "instances": imap.num_instances,
                    "rows": stages,
                },
            },
            indent=2,
        )
    )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
