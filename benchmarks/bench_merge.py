"""Times the pairwise tree merge (and voting) of a scan's 3D mask groups. Prints a table, writes JSON.

Two input sources:

* ``random``: a ScanNet-sized stand-in built in code — N points cut into objects (contiguous
  index runs), T frames each seeing a sliding window of ~``--frame-points`` points, with 10 %
  point dropout, and each frame's masks over- and under-segmented at random (~40 per frame).
* ``lift``: real frames — a synthetic scene (``--preset``, e.g. ``default`` or ``scannet``)
  rendered, segmented by the simulated CropFormer and lifted (slow: the scannet preset renders
  300 frames at 640×480; the lift time is reported but is not part of the merge time).

    .venv/bin/python benchmarks/bench_merge.py [--source random lift] [--preset default]
        [--frames 300] [--points 150000] [--repeat 3] [--out benchmarks/results/bench_merge.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ovmap.ops.groups import make_groups
from ovmap.ops.merge import TreeMerger
from ovmap.ops.vote import vote_superpoints

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_merge.json"


def random_frames(
    num_points: int, num_frames: int, frame_points: int, seed: int = 0, object_mean: int = 1000
):
    """Per-frame groups of a ring-shaped stand-in scan (see the module doc)."""
    rng = np.random.default_rng(seed)
    sizes = np.maximum(
        rng.lognormal(np.log(object_mean), 0.7, size=4 * num_points // object_mean), 30
    )
    bounds = np.cumsum(sizes).astype(np.int64)
    bounds = bounds[bounds < num_points]
    obj = np.searchsorted(bounds, np.arange(num_points), side="right")  # (N,) object of each point
    num_obj = int(obj.max()) + 1
    frames = []
    for t in range(num_frames):
        centre = int(t / num_frames * 2 * num_points)  # two loops around the scene
        idx = (centre + np.arange(frame_points) - frame_points // 2) % num_points
        idx = idx[rng.random(idx.shape[0]) > 0.1]  # occlusion / depth holes
        label = obj[idx].copy()
        split = rng.random(num_obj) < 0.15  # over-segmentation: second half gets its own mask
        half = (idx - np.r_[0, bounds][np.minimum(obj[idx], len(bounds))]) % 2 == 0
        label = np.where(split[label] & half, label + num_obj, label)
        merge = rng.random(2 * num_obj) < 0.1  # under-segmentation: joins the next object
        label = np.where(merge[label], (label + 1) % num_obj, label)
        _, group = np.unique(label, return_inverse=True)
        g = int(group.max()) + 1
        points = torch.from_numpy(np.ascontiguousarray(idx))
        gidx = torch.from_numpy(group.astype(np.int64))
        npts = torch.bincount(gidx, minlength=g)
        score = npts.float() * torch.from_numpy(rng.uniform(2.0, 4.0, size=g)).float()
        frames.append(make_groups(points, gidx, score, torch.full((g,), t), torch.arange(1, g + 1)))
    superpoint = torch.from_numpy(np.arange(num_points) // 200)
    return frames, superpoint


def lifted_frames(preset: str, seed: int = 0):
    """Per-frame groups of a rendered, segmented and lifted synthetic scene."""
    from ovmap.stages.lift import LiftStage, groups_per_frame
    from ovmap.synthetic import make_synthetic_scene
    from ovmap.synthetic.segmenter import SimulatedSegmenter

    scene = make_synthetic_scene(preset, seed=seed)
    seg, lift = SimulatedSegmenter(seed=seed), LiftStage()
    frames = []
    for i in range(len(scene.frames)):
        frame = scene.frames[i]
        frames += groups_per_frame(lift(scene.points, [frame], [seg(frame)]), 1)
    superpoint = getattr(scene, "superpoints", None)
    if superpoint is None:
        from ovmap.ops.superpoints import segment_mesh

        superpoint = segment_mesh(scene.points, scene.faces, relabel=True)
    return frames, superpoint.long(), scene.points


def _time(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def bench_postprocess(points, point_group, source: str, repeat: int) -> list[dict]:
    """Times the post-processing stage on the voted instances of a real scene."""
    from ovmap.stages.postprocess import PostprocessStage

    rows = []
    for k in (0, 20):
        stage = PostprocessStage(dbscan_eps=0.1, dbscan_min_samples=5, knn_smoothing_k=k)
        seconds, out = _time(lambda stage=stage: stage.run(points, point_group), repeat)
        rows.append(
            {
                "source": source,
                "op": f"postprocess[knn={k}]",
                "rule": "-",
                "frames": "-",
                "points": int(points.shape[0]),
                "groups_in": int(point_group.max()) + 1,
                "entries_in": int((point_group >= 0).sum()),
                "groups_out": int(out.source.shape[0]),
                "entries_out": int((out.point_instance >= 0).sum()),
                "merge_s": seconds,
                "vote_s": 0.0,
            }
        )
    return rows


def merge_frames(frames, rule: str = "ovmap", backend: str | None = None):
    """The scene's groups: every frame pushed through a ``TreeMerger``."""
    merger = TreeMerger(rule=rule, backend=backend)
    for f in frames:
        merger.push(f)
    return merger.finish()


def bench(frames, superpoint, num_points: int, source: str, repeat: int) -> list[dict]:
    rows = []
    entries = sum(f.num_entries for f in frames)
    groups_in = sum(f.num_groups for f in frames)
    # Warm the numba kernels (compiled or loaded from cache) outside the timing.
    merge_frames(frames[:3])
    configs = [
        ("TreeMerger", "ovmap", None, lambda: merge_frames(frames, rule="ovmap")),
        ("TreeMerger", "min_ratio", None, lambda: merge_frames(frames, rule="min_ratio")),
        ("TreeMerger[torch]", "ovmap", "torch", lambda: merge_frames(frames, backend="torch")),
    ]
    for name, rule, backend, fn in configs:
        reps = 1 if backend == "torch" else repeat
        seconds, out = _time(fn, reps)
        vote_s, _ = _time(
            lambda out=out: vote_superpoints(superpoint, out, int(superpoint.max()) + 1), reps
        )
        rows.append(
            {
                "source": source,
                "op": name,
                "rule": rule,
                "frames": len(frames),
                "points": num_points,
                "groups_in": groups_in,
                "entries_in": entries,
                "groups_out": out.num_groups,
                "entries_out": out.num_entries,
                "merge_s": seconds,
                "vote_s": vote_s,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", nargs="+", default=["random"], choices=["random", "lift"])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--points", type=int, default=150_000)
    parser.add_argument("--frame-points", type=int, default=40_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    rows, extra = [], {}
    for source in args.source:
        if source == "random":
            frames, sp = random_frames(args.points, args.frames, args.frame_points, args.seed)
            rows += bench(frames, sp, args.points, "random", args.repeat)
        else:
            start = time.perf_counter()
            frames, sp, points = lifted_frames(args.preset, args.seed)
            extra[f"render_segment_lift_{args.preset}_s"] = time.perf_counter() - start
            source = f"lift:{args.preset}"
            rows += bench(frames, sp, points.shape[0], source, args.repeat)
            voted = vote_superpoints(sp, merge_frames(frames), int(sp.max()) + 1).dominant[sp]
            rows += bench_postprocess(points, voted, source, args.repeat)

    head = [
        "source",
        "op",
        "rule",
        "frames",
        "groups_in",
        "entries_in",
        "groups_out",
        "entries_out",
    ]
    print(" | ".join(f"{h:>12}" for h in [*head, "merge_s", "vote_s"]))
    for r in rows:
        cells = [f"{r[h]!s:>12}" for h in head] + [f"{r['merge_s']:12.3f}", f"{r['vote_s']:12.3f}"]
        print(" | ".join(cells))
    result = {
        "benchmark": "pairwise tree merge of per-frame 3D mask groups + superpoint voting (CPU)",
        "host": {
            "cpus": os.cpu_count(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        },
        "args": {k: str(v) for k, v in vars(args).items()},
        **extra,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return rows


if __name__ == "__main__":
    main()
