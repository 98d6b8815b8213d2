"""Times the synthetic benchmark's scene generation and frame rendering for each preset.

Each preset runs in a fresh process, so its peak RSS is its own. Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_synthetic.py [--presets tiny default scannet] [--seed 0]
        [--out benchmarks/results/bench_synthetic.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_synthetic.json"


def _run(preset: str, seed: int) -> dict:
    """Generates one scene and renders all its frames (with sensor artefacts); returns figures."""
    import torch

    from ovmap.synthetic import make_synthetic_scene

    rss_import = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    scene = make_synthetic_scene(preset, seed=seed)
    t1 = time.perf_counter()
    _ = scene.frames.raycaster  # the Embree scene, made once per scene (its BVH on the first cast)
    t2 = time.perf_counter()
    per_frame = []
    valid = holes = 0.0
    for i in range(len(scene.frames)):
        start = time.perf_counter()
        frame = scene.frames[i]
        per_frame.append(time.perf_counter() - start)
        valid += float((frame.depth > 0).float().mean())
        holes += float((frame.depth == 0).float().mean())
    render = sum(per_frame)
    h, w = scene.frames.image_size
    n_obj = sum(not o["structure"] for o in scene.meta["objects"].values())
    return {
        "preset": preset,
        "seed": seed,
        "vertices": scene.num_points,
        "faces": int(scene.faces.shape[0]),
        "instances": n_obj,
        "frames": len(scene.frames),
        "image_size": [h, w],
        "generate_s": t1 - t0,
        "bvh_build_s": t2 - t1,
        "render_all_s": render,
        "render_frame_ms_mean": 1000 * render / len(per_frame),
        "render_frame_ms_max": 1000 * max(per_frame),
        "first_frame_ms": 1000 * per_frame[0],
        "total_s": (t2 - t0) + render,
        "raw_depth_valid_share": valid / len(per_frame),
        "raw_depth_hole_share": holes / len(per_frame),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_after_imports_mib": rss_import,
        "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "default", "scannet"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    ctx = mp.get_context("spawn")
    rows = []
    for preset in args.presets:
        with ctx.Pool(1) as pool:
            rows.append(pool.apply(_run, (preset, args.seed)))

    header = (
        f"{'preset':8} {'verts':>8} {'faces':>8} {'inst':>4} {'frames':>6} {'HxW':>8} "
        f"{'gen s':>6} {'1st ms':>6} {'render s':>8} {'ms/frame':>8} {'total s':>7} {'RSS MiB':>7} {'(imports)':>9}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['preset']:8} {r['vertices']:>8} {r['faces']:>8} {r['instances']:>4} {r['frames']:>6} "
            f"{'x'.join(map(str, r['image_size'])):>8} {r['generate_s']:>6.2f} {r['first_frame_ms']:>6.0f} "
            f"{r['render_all_s']:>8.2f} {r['render_frame_ms_mean']:>8.1f} {r['total_s']:>7.2f} "
            f"{r['peak_rss_mib']:>7.0f} {r['rss_after_imports_mib']:>9.0f}"
        )

    import open3d
    import torch

    report = {
        "benchmark": "synthetic scene generation + rendering (CPU, open3d Embree ray casting)",
        "host": {
            "cpus": os.cpu_count(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "open3d": open3d.__version__,
        },
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
