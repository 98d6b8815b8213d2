"""Live mapping without a prior: what a snapshot costs against the points of the map it makes.

A long stream of the ScanNet-format scene of ``bench_pipeline.py`` (by default every frame of
its 300-frame scan, ``--scene-stride 1``, written first) goes through the ``LiveMapper`` that
``ovmap-live experiment=live_no_prior`` builds (``ovmap.live.cli.live_mapper``; masks given,
CPU, one thread), and ``snapshot()`` is timed every ``--every`` frames (best of
``--repeat``: a snapshot leaves the stream as it was). Each snapshot records the grown cloud's
points, the points of the map it made (the cloud's, or the grown mesh's vertices when the
experiment fuses one) and where its time went (the pipeline's stages, wrapped where they
exist). ``--voxels`` repeats the stream with other cloud voxel sizes to reach more points;
``--experiment live_no_prior_cloud`` times the map made on the cloud itself (no mesh).

The fit, seconds = a + b · map points by least squares, is printed as seconds per 100k points
with the mean ``add`` of the same stream, so a user can pick ``live.snapshot_every``: a snapshot
every k frames adds about (a + b·N) / (k · add) to the stream's own time. Writes the JSON and a
plot of seconds against points (PIL, ``<out>.png``) under ``benchmarks/results/``.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_live_snapshot.py \\
        [--every 10] [--voxels 0.03 0.02] [--scene-stride 1] [--max-frames N] [--repeat 3] \\
        [--experiment live_no_prior] [--overrides KEY=VALUE ...] \\
        [--out benchmarks/results/bench_live_snapshot.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

STAGES = ("superpoints", "merge", "vote", "postprocess", "score")
"""The pipeline stages a snapshot runs, timed by name where the pipeline has them."""


class _Clock:
    """Seconds spent in the wrapped calls since the last ``reset``, by name."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def reset(self) -> None:
        self.seconds = {}

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

        return timed


class _TimedStage:
    """A stage whose call (``__call__`` and ``run``, ``refine``) is timed; attributes pass."""

    def __init__(self, stage, name: str, clock: _Clock):
        self._stage = stage
        self._call = clock.wrap(name, stage)
        for method in ("run", "refine", "extract"):
            if callable(getattr(stage, method, None)):
                setattr(self, method, clock.wrap(name, getattr(stage, method)))

    def __call__(self, *args, **kwargs):
        return self._call(*args, **kwargs)

    def __getattr__(self, attr):
        return getattr(self._stage, attr)


def _time_snapshots(live, clock: _Clock) -> None:
    """Wraps the mapper's stages (and its mesh's extraction) in ``clock``."""
    p = live.pipeline
    for name in STAGES:
        if hasattr(p, name):
            setattr(p, name, _TimedStage(getattr(p, name), name, clock))
    if getattr(live, "mesh", None) is not None:
        live.mesh.extract = clock.wrap("mesh extract", live.mesh.extract)
    merger = getattr(live, "_merger", None)
    if merger is not None and hasattr(merger, "current"):  # the merge of the tree's nodes
        merger.current = clock.wrap("merge tree", merger.current)


def _stream(cfg, scene, segmenter, every: int, repeat: int, max_frames: int | None) -> dict:
    from ovmap.live.cli import live_mapper

    def mapper():
        return live_mapper(cfg)

    warm = mapper()  # numba kernels load once
    for i in range(4):
        warm.add(scene.frames[i], segmenter(scene.frames[i]))
    warm.snapshot()
    del warm
    live = mapper()
    clock = _Clock()
    _time_snapshots(live, clock)
    n = len(scene.frames) if max_frames is None else min(max_frames, len(scene.frames))
    add, snaps = [], []
    for i in range(n):
        frame = scene.frames[i]
        masks = segmenter(frame)
        frame.rgb  # noqa: B018 - the colour decoded before the frame is timed
        start = time.perf_counter()
        live.add(frame, masks)
        add.append(time.perf_counter() - start)
        if (i + 1) % every and i != n - 1:
            continue
        best, parts = float("inf"), {}
        for _ in range(repeat):
            clock.reset()
            start = time.perf_counter()
            imap = live.snapshot()
            seconds = time.perf_counter() - start
            if seconds < best:
                best, parts = seconds, dict(clock.seconds)
                parts["other"] = seconds - sum(clock.seconds.values())
        snaps.append(
            {
                "frames": i + 1,
                "cloud_points": int(live.cloud.num_points),
                "map_points": int(imap.points.shape[0]),
                "instances": int(imap.num_instances),
                "seconds": round(best, 4),
                "stages_s": {k: round(v, 4) for k, v in parts.items()},  # "other": the rest
            }
        )
        print(f"frame {i + 1}: {snaps[-1]['map_points']} map points, {best:.3f} s", file=sys.stderr)
    return {
        "frames": n,
        "add_ms_mean": round(1000 * float(np.mean(add)), 2),
        "add_ms_p50": round(1000 * float(np.percentile(add, 50)), 2),
        "mesh": getattr(live, "mesh", None) is not None,
        "snapshots": snaps,
    }


def fit_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of the least-squares line y = a + b·x.

    Example:
        >>> fit_line(np.array([0.0, 1.0, 2.0]), np.array([1.0, 3.0, 5.0]))
        (1.0, 2.0)
    """
    b, a = np.polyfit(x, y, 1)
    return round(float(a), 6), round(float(b), 9)


def plot(rows: list[dict], a: float, b: float, path: Path) -> None:
    """A PNG of snapshot seconds against map points, one colour per row, and the fitted line
    (PIL only: matplotlib is not among the project's dependencies)."""
    from PIL import Image, ImageDraw

    w, h, m = 760, 420, 56
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    xs = [s["map_points"] for r in rows for s in r["snapshots"]]
    ys = [s["seconds"] for r in rows for s in r["snapshots"]]
    x_top, y_top = max(xs) * 1.08, max(ys) * 1.15

    def at(x: float, y: float) -> tuple[float, float]:
        return m + (w - 1.5 * m) * x / x_top, h - m - (h - 1.5 * m) * y / y_top

    d.line([(m, m // 2), (m, h - m), (w - m // 2, h - m)], fill="black")
    for t in range(5):
        _, y = at(0, y_top * t / 4)
        d.text((6, y - 6), f"{y_top * t / 4:.2f}", fill="black")
        x, _ = at(x_top * t / 4, 0)
        d.text((x - 14, h - m + 8), f"{x_top * t / 4 / 1000:.0f}k", fill="black")
    d.text((w // 2 - 60, h - 22), "points in the map", fill="black")
    d.text((m + 6, 4), "LiveMapper.snapshot() seconds against the map's points", fill="black")
    x0 = max(0.0, -a / b) if b > 0 else 0.0  # the line from where it leaves the x axis
    d.line([at(x0, a + b * x0), at(x_top, a + b * x_top)], fill="#888888", width=1)
    d.text(
        (m + 10, m // 2 + 8), f"fit: {a:.3f} s + {1e5 * b:.3f} s per 100k points", fill="#555555"
    )
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"]
    for j, r in enumerate(rows):
        c = colours[j % len(colours)]
        for s in r["snapshots"]:
            x, y = at(s["map_points"], s["seconds"])
            d.ellipse([x - 3, y - 3, x + 3, y + 3], outline=c, fill=c)
        d.text((w - 260, h - m - 16 * (len(rows) - j) - 8), r["label"], fill=c)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main() -> None:
    from bench_live_floors import live_no_prior_config
    from bench_pipeline import read_scannet_format_scene

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--every", type=int, default=10, help="snapshot every N frames")
    parser.add_argument("--voxels", type=float, nargs="+", default=[0.03], help="cloud voxels, m")
    parser.add_argument("--scene-stride", type=int, default=1, help="frames of the scan kept")
    parser.add_argument("--max-frames", type=int, help="stream the first N frames")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many per snapshot")
    parser.add_argument(
        "--experiment",
        default="live_no_prior",
        help="the experiment(s), e.g. live_no_prior_cloud or ovmap_paper,live_no_prior",
    )
    parser.add_argument(
        "--overrides", nargs="*", default=[], help="config overrides, e.g. live.mesh=null"
    )
    parser.add_argument(
        "--scene-root",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ovmap_bench_scannet_format",
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_live_snapshot.json"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    scene, segmenter, info = read_scannet_format_scene(args.scene_root, args.scene_stride)
    segmenter.prepare(scene)
    load_before = os.getloadavg()
    rows = []
    for voxel in args.voxels:
        overrides = [f"live.cloud.voxel={voxel}", *args.overrides]
        live_cfg = live_no_prior_config(overrides, args.experiment)
        row = _stream(live_cfg, scene, segmenter, args.every, args.repeat, args.max_frames)
        rows.append({"label": f"cloud voxel {100 * voxel:g} cm", "voxel": voxel, **row})
    snaps = [s for r in rows for s in r["snapshots"]]
    a, b = fit_line(
        np.array([s["map_points"] for s in snaps], np.float64),
        np.array([s["seconds"] for s in snaps], np.float64),
    )
    print(
        f"scene {info['scene']}: {info['frames']} frames of 640x480, a snapshot every "
        f"{args.every}; 1 thread; {'grown mesh' if rows[0]['mesh'] else 'grown cloud'} maps"
    )
    print(f"{'cloud voxel':>11} {'frames':>6} {'cloud pts':>9} {'map pts':>8} {'inst':>5} {'s':>7}")
    for r in rows:
        for s in r["snapshots"]:
            print(
                f"{r['voxel']:>11} {s['frames']:>6} {s['cloud_points']:>9} {s['map_points']:>8} "
                f"{s['instances']:>5} {s['seconds']:>7.3f}"
            )
    add_ms = float(np.mean([r["add_ms_mean"] for r in rows]))
    n_end = max(s["map_points"] for s in snaps)
    at_end = a + b * n_end
    frames_worth = at_end / (add_ms / 1000)
    fit = (
        f"snapshot ≈ {a:.3f} s + {1e5 * b:.3f} s per 100k map points (least squares over "
        f"{len(snaps)} snapshots); at {n_end} points {at_end:.2f} s, the time of "
        f"{frames_worth:.0f} frames' add ({add_ms:.0f} ms a frame): live.snapshot_every=k adds "
        f"about {frames_worth:.0f}/k of the stream's own time ("
        + ", ".join(f"k={k}: +{100 * frames_worth / k:.0f}%" for k in (25, 50, 100))
        + ")"
    )
    print(fit)
    report = {
        "benchmark": "live mapping without a prior: snapshot seconds against map points (CPU)",
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
        },
        "scene": info,
        "every": args.every,
        "experiment": args.experiment,
        "overrides": args.overrides,
        "fit": {
            "intercept_s": a,
            "s_per_point": b,
            "s_per_100k_points": round(1e5 * b, 4),
            "add_ms_mean": round(add_ms, 2),
            "frames_of_add_per_snapshot_at_end": round(frames_worth, 1),
        },
        "summary": fit,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    png = args.out.with_suffix(".png")
    plot(rows, a, b, png)
    print(f"wrote {args.out} and {png}")


if __name__ == "__main__":
    main()
