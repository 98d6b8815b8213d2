"""Synthetic depth by source: the splat of the scene cloud beside the release's dense cloud.

On a synthetic scene (default: ``tiny``, seed 0, all its frames) each ``DepthStage`` source
renders every frame; each row gives the share of pixels with a value, the share of the pixels
the clean ray-cast depth covers that get one, the median |Δ| to the clean ray-cast depth and to
the raw (sensor-artefact) depth where both have a value, the share within 3 cm of the clean
depth, the dense cloud's size and the time (prepare + render). Prints a table and writes JSON.

    .venv/bin/python benchmarks/depth_sources.py [--preset tiny] [--seed 0] [--frames N]
        [--out benchmarks/results/depth_sources.json]

Rows: ``splat`` (``depth.source=splat``, the default), ``release_cloud`` (every 10th frame
fused, as the release), ``release_cloud_stride1`` (every frame fused), ``release_cloud_mm``
(with ``depth.round_mm=true``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from ovmap.stages.depth import DepthStage
from ovmap.synthetic import make_synthetic_scene

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "depth_sources.json"
ROWS = {
    "splat": {},
    "release_cloud": {"source": "release_cloud"},
    "release_cloud_stride1": {"source": "release_cloud", "cloud_stride": 1},
    "release_cloud_mm": {"source": "release_cloud", "round_mm": True},
}


def _row(syn: torch.Tensor, clean: torch.Tensor, raw: torch.Tensor) -> dict:
    has = syn > 0
    vs_clean = has & (clean > 0)
    vs_raw = has & (raw > 0)
    err = (syn - clean).abs()
    return {
        "filled": float(has.double().mean()),
        "covers_clean": float(vs_clean.sum() / (clean > 0).sum()),
        "median_abs_err_clean_mm": 1000 * float(err[vs_clean].median()),
        "median_abs_err_raw_mm": 1000 * float((syn - raw).abs()[vs_raw].median()),
        "within_3cm_clean": float((err[vs_clean] < 0.03).double().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=None, help="frames (default: the preset's)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    overrides = {} if args.frames is None else {"frames": args.frames}
    scene = make_synthetic_scene(args.preset, seed=args.seed, **overrides)
    n = len(scene.frames)
    frames = [scene.frames[i] for i in range(n)]
    clean = torch.stack([scene.frames.render(i, artefacts=False).depth for i in range(n)])
    raw = torch.stack([f.depth for f in frames])
    rows = {}
    print(f"{scene.name}: {n} frames of {frames[0].image_size[0]}x{frames[0].image_size[1]}")
    print(
        f"{'source':24s} {'filled':>7s} {'covers':>7s} {'|Δ| clean':>10s} {'|Δ| raw':>8s} "
        f"{'<3cm':>6s} {'dense pts':>10s} {'s':>6s}"
    )
    for name, kw in ROWS.items():
        stage = DepthStage("synthetic", **kw)
        start = time.perf_counter()
        stage.prepare(scene)
        syn = stage(scene.points, frames)
        seconds = time.perf_counter() - start
        dense = None if stage._dense is None else int(stage._dense.shape[0])
        rows[name] = {**_row(syn, clean, raw), "dense_points": dense, "seconds": seconds}
        r = rows[name]
        print(
            f"{name:24s} {r['filled']:7.3f} {r['covers_clean']:7.3f} "
            f"{r['median_abs_err_clean_mm']:8.2f}mm {r['median_abs_err_raw_mm']:6.2f}mm "
            f"{r['within_3cm_clean']:6.3f} {dense if dense is not None else '-':>10} "
            f"{seconds:6.1f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "scene": scene.name,
        "frames": n,
        "image_size": list(frames[0].image_size),
        "machine": platform.platform(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
