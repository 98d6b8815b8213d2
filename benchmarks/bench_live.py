"""Live mapping with a prior cloud: per-frame latency of ``LiveMapper.add`` and of snapshots.

Masks are given (2D segmentation is not timed), frames are read before they are timed, and
the prior is the scene's own mesh. Scenes: the ``scannet`` preset from ``bench_pipeline.py``'s
memory-mapped frame cache (147k vertices, 300 frames) and its ScanNet-format scene (98k
vertices, 150 frames, read through ``dataset=scannet segmenter=precomputed``). Reports the
p50 / p95 / max latency of ``add`` (depth, lift, the merge tree's push), the time of a
``snapshot()`` every ``--every`` frames and at the end, and the process's peak RSS at every
snapshot. Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_live.py [--every 50] [--out benchmarks/results/bench_live.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _scenes(args) -> list[tuple[str, object, object]]:
    from bench_pipeline import (
        _compose,
        build_cache,
        scannet_overrides,
        scene_folder,
        write_scannet_format_scene,
    )
    from hydra.utils import instantiate

    from ovmap.segment2d.frame_cache import CachedFrameSource, CachedSegmenter
    from ovmap.synthetic import make_synthetic_scene

    build_cache(args.cache, 0)
    preset = make_synthetic_scene("scannet", seed=0)
    preset = dataclasses.replace(preset, frames=CachedFrameSource(args.cache))
    root = scene_folder(args.scene_root, (480, 640))
    info = write_scannet_format_scene(root, (480, 640))
    overrides = scannet_overrides(root, info["scene"])
    cfg = _compose("ovmap_paper", overrides)
    scannet = instantiate(cfg.dataset).load_scene(info["scene"])
    return [
        ("scannet preset (147k vertices)", preset, CachedSegmenter(args.cache)),
        ("ScanNet-format (98k vertices)", scannet, instantiate(cfg.segmenter)),
    ]


def main() -> None:
    from bench_pipeline import _compose
    from hydra.utils import instantiate

    from ovmap.live import LiveMapper

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--every", type=int, default=50, help="snapshot every N frames")
    tmp = Path(tempfile.gettempdir())
    parser.add_argument("--cache", type=Path, default=tmp / "ovmap_bench_scannet_s0")
    parser.add_argument("--scene-root", type=Path, default=tmp / "ovmap_bench_scannet_format")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_live.json"
    )
    args = parser.parse_args()
    cfg = _compose("ovmap_paper", ["pictures=false"])
    rows = []
    for name, scene, segmenter in _scenes(args):
        segmenter.prepare(scene)
        n = len(scene.frames)
        warm = LiveMapper(instantiate(cfg.pipeline), scene)  # numba kernels load once
        for i in range(4):
            warm.add(scene.frames[i], segmenter(scene.frames[i]))
        warm.snapshot()
        live = LiveMapper(instantiate(cfg.pipeline), scene)
        latency, snapshots = [], []
        for i in range(n):
            frame = scene.frames[i]
            masks = segmenter(frame)
            t0 = time.perf_counter()
            live.add(frame, masks)
            latency.append(time.perf_counter() - t0)
            if (i + 1) % args.every == 0 or i == n - 1:
                t0 = time.perf_counter()
                imap = live.snapshot()
                snapshots.append(
                    {
                        "frames": i + 1,
                        "seconds": round(time.perf_counter() - t0, 3),
                        "instances": imap.num_instances,
                        "peak_rss_gb": round(
                            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3
                        ),
                    }
                )
        ms = 1000 * np.asarray(latency)
        rows.append(
            {
                "scene": name,
                "frames": n,
                "add_ms": {
                    "p50": round(float(np.percentile(ms, 50)), 2),
                    "p95": round(float(np.percentile(ms, 95)), 2),
                    "max": round(float(ms.max()), 2),
                    "mean": round(float(ms.mean()), 2),
                },
                "snapshots": snapshots,
            }
        )
    print(f"{'scene':32} {'frames':>6} {'add p50':>8} {'p95':>7} {'max':>7}  snapshots (frames: s)")
    for r in rows:
        a = r["add_ms"]
        snaps = ", ".join(f"{s['frames']}: {s['seconds']:.2f}" for s in r["snapshots"])
        print(
            f"{r['scene']:32} {r['frames']:>6} {a['p50']:>8.1f} {a['p95']:>7.1f} {a['max']:>7.1f}  {snaps}"
        )
    report = {
        "benchmark": "live mapping, prior cloud, masks given (CPU)",
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
        },
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
