"""Times synthetic depth (the splat of the scene cloud) and supplemented depth; checks pinholes.

On the synthetic ``scannet`` preset (~150k vertices, 640×480): ``render_synthetic_depth`` per
frame for several batch sizes and settings (cameras only, from ``scene.frames.poses()`` /
``intrinsics()``: nothing is ray-cast), ``supplement_depth``, the once-per-scene preparation
(spacing estimate, vertex normals), and on a few frames the agreement with the clean ray-cast
depth: pinholes (clean depth valid but the splat 0 or > clean + 5 cm), |Δ| < 3 cm, overhang.
Each batch is timed as the best of ``--repeat`` runs (other jobs share the 2 cores). Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_depth.py [--frames 60] [--check-frames 5] [--repeat 3]
        [--spacing 0.036] [--out benchmarks/results/bench_depth.json]

Settings without ``_torch`` run the numba CPU kernel (``depth.backend=auto``), the ``_torch``
ones the tensor ops (``depth.backend=torch``, what a GPU runs).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from ovmap.ops.depth import estimate_point_spacing, render_synthetic_depth, supplement_depth
from ovmap.ops.geometry import vertex_normals
from ovmap.synthetic import make_synthetic_scene

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_depth.json"
BATCHES = (1, 4, 8, 16)
SETTINGS = {  # name → render_synthetic_depth keywords (normals filled in below)
    "default": {"close": True, "normals": True},  # what DepthStage does on a mesh
    "no_normals": {"close": True, "normals": False},  # a bare cloud
    "splat_only": {"close": False, "normals": False},  # the plain z-buffer splat
    # the same three with the tensor ops (depth.backend=torch; what a GPU runs)
    "default_torch": {"close": True, "normals": True, "backend": "torch"},
    "no_normals_torch": {"close": True, "normals": False, "backend": "torch"},
    "splat_only_torch": {"close": False, "normals": False, "backend": "torch"},
}


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _depth_check(syn: torch.Tensor, clean: torch.Tensor) -> dict:
    """Agreement of splat depth with clean ray-cast depth over the pixels where clean is valid."""
    valid = clean > 0
    n = float(valid.sum())
    err = syn - clean
    both = valid & (syn > 0)
    return {
        "pinhole_share": float((valid & ((syn == 0) | (err > 0.05))).sum()) / n,
        "zero_share": float((valid & (syn == 0)).sum()) / n,
        "within_3cm_share": float((both & (err.abs() < 0.03)).sum()) / float(both.sum()),
        "nearer_3cm_share": float((both & (err < -0.03)).sum()) / float(both.sum()),
        "farther_3cm_share": float((both & (err > 0.03)).sum()) / float(both.sum()),
        "median_abs_err_mm": 1000 * float(err[both].abs().median()),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="scannet")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--spacing", type=float, default=None, help="mesh spacing, m (0.036: ~98k vertices)"
    )
    parser.add_argument(
        "--frames", type=int, default=60, help="frames timed (spread over the scan)"
    )
    parser.add_argument("--check-frames", type=int, default=5, help="frames ray-cast for checks")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    extra = {} if args.spacing is None else {"spacing": args.spacing}
    scene = make_synthetic_scene(args.preset, seed=args.seed, **extra)
    total = len(scene.frames)
    step = max(1, total // args.frames)
    idx = list(range(0, total, step))[: args.frames]
    poses, K = scene.frames.poses()[idx], scene.frames.intrinsics()[idx]
    size = scene.frames.image_size
    points = scene.points

    t0 = time.perf_counter()
    spacing = estimate_point_spacing(points, scene.faces)
    t1 = time.perf_counter()
    normals = vertex_normals(points, scene.faces)
    t2 = time.perf_counter()
    spacing_cloud = estimate_point_spacing(points)
    t3 = time.perf_counter()
    prepare = {
        "spacing_mesh_m": spacing,
        "spacing_mesh_ms": 1000 * (t1 - t0),
        "spacing_cloud_m": spacing_cloud,
        "spacing_cloud_ms": 1000 * (t3 - t2),
        "vertex_normals_ms": 1000 * (t2 - t1),
        "preset_spacing_m": scene.meta["params"]["spacing"],
    }

    def render(sub_k, sub_poses, setting):
        kw = dict(SETTINGS[setting])
        kw["normals"] = normals if kw["normals"] else None
        return render_synthetic_depth(points, sub_k, sub_poses, size, spacing, **kw)

    timings = []
    for setting in SETTINGS:
        for b in BATCHES:
            render(K[:b], poses[:b], setting)  # warm-up
            # best of `repeat` per batch, summed: robust to other jobs sharing the cores
            seconds = sum(
                _best(
                    lambda s=s, b=b, m=setting: render(K[s : s + b], poses[s : s + b], m),
                    args.repeat,
                )
                for s in range(0, len(idx), b)
            )
            timings.append(
                {"setting": setting, "batch": b, "ms_per_frame": 1000 * seconds / len(idx)}
            )

    raw = torch.rand(16, *size)
    raw[raw < 0.2] = 0
    syn = render(K[:16], poses[:16], "default")
    supplement_ms = 1000 * _best(lambda: supplement_depth(raw, syn), 5 * args.repeat) / 16

    check_idx = idx[:: max(1, len(idx) // args.check_frames)][: args.check_frames]
    clean = torch.stack([scene.frames.render(i, artefacts=False).depth for i in check_idx])
    sel = [idx.index(i) for i in check_idx]
    checks = {
        setting: _depth_check(render(K[sel], poses[sel], setting), clean) for setting in SETTINGS
    }

    print(f"{args.preset} s{args.seed}: {points.shape[0]} points, {size[1]}x{size[0]}, ")
    print(
        f"spacing {spacing * 100:.2f} cm (mesh, {prepare['spacing_mesh_ms']:.0f} ms), "
        f"{spacing_cloud * 100:.2f} cm (cloud, {prepare['spacing_cloud_ms']:.0f} ms), "
        f"normals {prepare['vertex_normals_ms']:.0f} ms; load average {os.getloadavg()[0]:.2f}"
    )
    header = f"{'setting':16} " + " ".join(f"{'B=' + str(b):>8}" for b in BATCHES) + "   ms/frame"
    print(header)
    print("-" * len(header))
    for setting in SETTINGS:
        row = [t["ms_per_frame"] for t in timings if t["setting"] == setting]
        print(f"{setting:16} " + " ".join(f"{x:8.2f}" for x in row))
    print(f"supplement_depth: {supplement_ms:.3f} ms/frame")
    print(f"\nchecks on frames {check_idx} against clean ray-cast depth:")
    print(
        f"{'setting':16} {'pinholes':>9} {'zeros':>9} {'|Δ|<3cm':>9} {'nearer':>9} "
        f"{'farther':>9} {'median mm':>9}"
    )
    for setting, c in checks.items():
        print(
            f"{setting:16} {c['pinhole_share']:9.5f} {c['zero_share']:9.5f} "
            f"{c['within_3cm_share']:9.4f} {c['nearer_3cm_share']:9.4f} "
            f"{c['farther_3cm_share']:9.4f} {c['median_abs_err_mm']:9.2f}"
        )

    report = {
        "benchmark": "synthetic depth splat + supplemented depth (CPU)",
        "host": {
            "cpus": os.cpu_count(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "load_average_1min": os.getloadavg()[0],
        },
        "scene": {
            "preset": args.preset,
            "seed": args.seed,
            "points": int(points.shape[0]),
            "image_size": list(size),
            "frames_timed": len(idx),
            "check_frames": check_idx,
        },
        "prepare": prepare,
        "render_ms_per_frame": timings,
        "supplement_ms_per_frame": supplement_ms,
        "checks": checks,
        "settings": {k: {**v, "splat_scale": 1.0} for k, v in SETTINGS.items()},
        "note": "settings without _torch run the numba CPU kernel (depth.backend=auto)",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
