"""Speed of ops/superpoints: segment_mesh (warm numba JIT) on ScanNet-sized meshes, step by step."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere in the repo

from ovmap.ops import superpoints as sp
from ovmap.synthetic import make_synthetic_scene
from ovmap.utils.io import write_text_atomic

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_superpoints.json"


def wavy_grid(vertices: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A noisy wavy height field of about ``vertices`` vertices (2 triangles per grid cell)."""
    n = round(vertices**0.5)
    x, y = np.meshgrid(np.linspace(0, 8, n), np.linspace(0, 8, n), indexing="ij")
    z = 0.3 * np.sin(2 * x) * np.cos(1.5 * y) + np.random.default_rng(seed).normal(
        0, 0.003, x.shape
    )
    points = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return torch.from_numpy(points), torch.from_numpy(faces.astype(np.int64))


def _stats(times: list[float]) -> dict:
    return {"min_s": min(times), "median_s": statistics.median(times), "runs": len(times)}


def time_mesh(points: torch.Tensor, faces: torch.Tensor, k: float, m: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    sp.segment_mesh(points, faces, k, m)  # JIT compile or load from numba's cache
    first = time.perf_counter() - t0
    steps = {name: [] for name in ("normals", "edges", "sort", "union_find", "total")}
    for _ in range(repeats):
        t0 = time.perf_counter()
        seg = sp.segment_mesh(points, faces, k, m)
        steps["total"].append(time.perf_counter() - t0)
        p, f = points.numpy(), faces.numpy()
        t0 = time.perf_counter()
        normals = sp._running_mean_normals(p.shape[0], f, sp._face_unit_normals(p, f))
        t1 = time.perf_counter()
        a, b, w = sp._edges_np(p, f, normals)
        t2 = time.perf_counter()
        order = np.argsort(w, kind="stable")
        t3 = time.perf_counter()
        sp._felzenszwalb_roots(p.shape[0], a[order], b[order], w[order], w.dtype.type(k), m)
        t4 = time.perf_counter()
        for name, dt in zip(
            ("normals", "edges", "sort", "union_find"), (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
        ):
            steps[name].append(dt)
    return {
        "vertices": int(points.shape[0]),
        "faces": int(faces.shape[0]),
        "edges": 3 * int(faces.shape[0]),
        "segments": int(torch.unique(seg).numel()),
        "first_call_s": first,
        **{name: _stats(times) for name, times in steps.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--k-thresh", type=float, default=0.05)
    parser.add_argument("--seg-min-verts", type=int, default=20)
    parser.add_argument("--grid-vertices", type=int, default=150_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    scene = make_synthetic_scene("scannet", seed=args.seed)  # mesh only: no frame is rendered
    build_s = time.perf_counter() - t0
    meshes = {
        f"synthetic scannet s{args.seed}": (scene.points, scene.faces),
        "wavy noisy grid": wavy_grid(args.grid_vertices, args.seed),
    }
    results = {
        "benchmark": "ovmap.ops.superpoints.segment_mesh (CPU, numba union-find, warm JIT)",
        "config": vars(args) | {"out": str(args.out)},
        "environment": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "numba": numba.__version__,
            "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
        },
        "build_synthetic_mesh_s": build_s,
        "meshes": {
            name: time_mesh(p, f, args.k_thresh, args.seg_min_verts, args.repeats)
            for name, (p, f) in meshes.items()
        },
    }
    print(
        f"segment_mesh, k_thresh={args.k_thresh:g}, seg_min_verts={args.seg_min_verts}, "
        f"min / median of {args.repeats} warm runs (s)"
    )
    header = f"{'mesh':<22} {'verts':>7} {'faces':>7} {'segs':>5} {'1st call':>8}"
    header += "".join(f" {s:>10}" for s in ("normals", "edges", "sort", "union_find", "total"))
    print(header)
    for name, r in results["meshes"].items():
        row = f"{name:<22} {r['vertices']:>7} {r['faces']:>7} {r['segments']:>5} {r['first_call_s']:>8.3f}"
        row += "".join(
            f" {r[s]['min_s']:>10.4f}" for s in ("normals", "edges", "sort", "union_find")
        )
        row += f" {r['total']['min_s']:>5.3f}/{r['total']['median_s']:.3f}"
        print(row)
    write_text_atomic(args.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
