"""The lift, post-process and superpoint stages beside what their core step needs on this machine.

Each stage is timed as the pipeline runs it (``experiment=ovmap_paper`` stage objects, CPU) on
the ``bench_pipeline.py`` ScanNet-format scene (written by that script first), and beside it the
*floor*: the one step any implementation of the stage has to do, done by the fastest routine at
hand, with nothing else around it:

- **lift** (per frame, the batch of 8 the pipeline lifts): every point projected and the depth
  and label pixel under it read (``ovmap.ops.lift_numba.attach_visible``), plus one pass over the
  label images for the masks' pixel counts (``label_histogram``): what a projection lift reads.
- **post-process** (the voted map): every instance point's neighbour count within ``eps``, by
  scipy's k-d tree (``query_ball_point(return_length=True)``, both cores): the core-point test
  that any DBSCAN has to make.
- **superpoints** (the mesh): Felzenszwalb's own two steps on the mesh's edge weights, the
  stable sort of the 3 weights per face (``np.argsort(kind="stable")``: equal weights keep face
  order) and the one union-find pass over the sorted edges; computing the weights, the normals
  and the checks around them is what the stage adds.
- and the machine's memory copy bandwidth (``np.copyto`` of 256 MB) for scale.

Every figure is the best of ``--repeat`` runs. Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_floors.py [--repeat 5] [--out benchmarks/results/bench_floors.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> None:
    from bench_depth import _best
    from bench_pipeline import _compose, scannet_overrides, write_scannet_format_scene
    from hydra.utils import instantiate
    from scipy.spatial import cKDTree

    from ovmap.ops.lift_numba import attach_visible, label_histogram
    from ovmap.ops.superpoints import (
        _edges_numba,
        _felzenszwalb_roots,
        _normals_np,
        segment_mesh,
    )
    from ovmap.pipeline import iter_frame_batches
    from ovmap.stages.lift import groups_per_frame, labels_on_depth_grid

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument(
        "--scene-root",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ovmap_bench_scannet_format" / "colour480x640",
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_floors.json"
    )
    args = parser.parse_args()
    info = write_scannet_format_scene(args.scene_root, (480, 640))
    overrides = scannet_overrides(args.scene_root, info["scene"])
    cfg = _compose("ovmap_paper", overrides)
    scene = instantiate(cfg.dataset).load_scene(info["scene"])
    segmenter = instantiate(cfg.segmenter)
    segmenter.prepare(scene)
    pipeline = instantiate(cfg.pipeline)
    points = scene.points
    n = points.shape[0]

    # ---- lift: 8 frames as the pipeline batches them
    frames = [scene.frames[i] for i in range(0, 80, 10)]
    masks = [segmenter(f) for f in frames]
    depth = pipeline.depth(points, frames)  # (8, H, W) supplemented
    lift = lambda: pipeline.lift(points, frames, masks, depths=list(depth))  # noqa: E731
    lift()
    lift_s = _best(lift, args.repeat) / len(frames)
    labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
    b, h, w = labels.shape
    pts = points.numpy()
    l_np = labels.reshape(b, -1).to(torch.int32).numpy()
    d_np = depth.reshape(b, -1).numpy()
    poses = torch.stack([f.cam_to_world for f in frames]).double().numpy()
    Ks = torch.stack([f.K for f in frames]).double().numpy()
    out_p, out_l = np.empty(n, np.int64), np.empty(n, np.int64)

    def lift_floor() -> None:
        for f in range(b):
            R, t = np.ascontiguousarray(poses[f, :3, :3]), np.ascontiguousarray(poses[f, :3, 3])
            k = Ks[f]
            attach_visible(
                pts, R, t, k[0, 0], k[1, 1], k[0, 2], k[1, 2], d_np[f], l_np[f], h, w,
                np.float32(0.03), out_p, out_l,
            )  # fmt: skip
        label_histogram(l_np, int(l_np.max()) + 1)

    lift_floor()
    lift_floor_s = _best(lift_floor, args.repeat) / len(frames)

    # ---- post-process: the voted map of the whole scene
    superpoints = pipeline.superpoints.run(scene)
    merger = pipeline.merge.start()
    pipeline.depth.prepare(scene)
    for fr, ms in iter_frame_batches(scene, segmenter, 8):
        lifted = pipeline.lift(points, fr, ms, depths=list(pipeline.depth(points, fr)))
        for g in groups_per_frame(lifted, num_frames=len(fr)):
            merger.push(g)
    merged = pipeline.merge.refine(merger.finish(), points)
    voted = pipeline.vote(superpoints.superpoint, merged, superpoints.num_superpoints)
    post = lambda: pipeline.postprocess.run(points, voted.point_group)  # noqa: E731
    post()
    post_s = _best(post, args.repeat)
    assigned = (voted.point_group >= 0).nonzero().squeeze(1)
    imap_points = points[assigned].double().numpy()
    eps = float(pipeline.postprocess.dbscan_eps)

    def post_floor() -> None:
        cKDTree(imap_points).query_ball_point(imap_points, eps, return_length=True, workers=-1)

    post_floor_s = _best(post_floor, args.repeat)

    # ---- superpoints: Felzenszwalb on the mesh
    faces = scene.faces
    sp = lambda: segment_mesh(points, faces, 0.05, 20)  # noqa: E731
    sp()
    sp_s = _best(sp, args.repeat)
    p_np, normals = _normals_np(points, faces)
    a, b_, wts = _edges_numba(p_np, np.ascontiguousarray(faces.numpy()), normals)

    def sp_floor() -> None:
        order = np.argsort(wts, kind="stable")
        _felzenszwalb_roots(
            p_np.shape[0], a[order], b_[order], wts[order], wts.dtype.type(0.05), 20
        )

    sp_floor()
    sp_floor_s = _best(sp_floor, args.repeat)

    # ---- memory bandwidth for scale
    src = np.ones(2**25, np.float64)  # 256 MB
    dst = np.empty_like(src)
    copy_s = _best(lambda: np.copyto(dst, src), args.repeat)
    bandwidth = 2 * src.nbytes / copy_s / 1e9  # read + write

    rows = [
        ("lift, per frame", lift_s, lift_floor_s, "project + read depth/label under each point; label histogram"),
        ("post-process, scene", post_s, post_floor_s, f"neighbour counts within {eps} m (k-d tree, 2 threads)"),
        ("superpoints, scene", sp_s, sp_floor_s, "stable sort of the edge weights + union-find pass"),
    ]  # fmt: skip
    print(
        f"scene {info['scene']}: {n} vertices, {faces.shape[0]} faces, "
        f"{assigned.numel()} points in instances; copy bandwidth {bandwidth:.1f} GB/s"
    )
    print(f"{'stage':22} {'ms':>9} {'floor ms':>9} {'× floor':>8}  floor")
    for name, t, f, what in rows:
        print(f"{name:22} {1000 * t:9.2f} {1000 * f:9.2f} {t / f:8.2f}  {what}")
    report = {
        "benchmark": "stages beside their floors (CPU)",
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "copy_bandwidth_gb_s": round(bandwidth, 2),
        },
        "scene": {**info, "faces": int(faces.shape[0]), "instance_points": int(assigned.numel())},
        "rows": [
            {
                "stage": name,
                "ms": round(1000 * t, 3),
                "floor_ms": round(1000 * f, 3),
                "ratio": round(t / f, 2),
                "floor": what,
            }
            for name, t, f, what in rows
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
