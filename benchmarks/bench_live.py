"""Live mapping: per-frame latency of ``LiveMapper.add``, snapshots and memory, with and without a prior.

Masks are given (2D segmentation is not timed), frames are read before they are timed. The
config and the mapper are ``ovmap-live``'s own (``conf/live.yaml``, the framework's pipeline,
``ovmap.live.cli.live_mapper``; ``--experiment`` adds one, e.g. ``ovmap_paper``). Modes
(``MODES``): ``prior`` (the scene's own mesh), ``no prior`` (the cloud grown from the frames and
a mesh fused beside it, ``experiment=live_no_prior``) and ``no prior cloud`` (the map on the
grown cloud, ``experiment=live_no_prior_cloud``). Scenes: the ``scannet`` preset from
``bench_pipeline.py``'s memory-mapped frame cache (147k vertices, 300 frames) and its
ScanNet-format scene (98k vertices, 150 frames, read through ``dataset=scannet
segmenter=precomputed``). Reports the p50 / p95 / max latency of ``add`` (no prior: cloud growth
and its rendering too, and the mesh's fusion; depth, lift, the merge tree's push), the time of a
``snapshot()`` every ``--every`` frames and at the end, the anonymous resident memory after every
frame (plotted against frames beside the JSON, ``<out>.rss.png``; file-backed pages of the
memory-mapped frame cache left out), what the mapper itself holds (``LiveMapper.nbytes``) and the
cloud's size. Prints a table and writes JSON.

Threads follow the thread policy (``--threads``, as ``threads=`` of ``ovmap-live``: ``auto`` is
one compute thread; ``ovmap.utils.threads``). ``--load N [M ...]`` times every row under each
load: N processes of its own spinning on arithmetic for the row (``ovmap.testing.load``: bounded
by ``--load-seconds`` and by this process's life, stopped and reaped when the row ends); each row
records its load (processes, load average before and after, the CPU seconds each spinner got)
and the thread counts. ``--load 0 2`` gives the quiet and the loaded rows in one call.

    .venv/bin/python benchmarks/bench_live.py [--every 50] [--device cuda] [--threads auto]
        [--load 0 2] [--max-frames N] [--out benchmarks/results/bench_live.json]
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
        build_cache,
        scannet_overrides,
        scene_folder,
        write_scannet_format_scene,
    )
    from hydra.utils import instantiate

    from ovmap.segment2d.frame_cache import CachedFrameSource, FrameCacheSegmenter
    from ovmap.synthetic import make_synthetic_scene

    out = []
    if "preset" in args.scenes:
        build_cache(args.cache, 0)
        preset = make_synthetic_scene("scannet", seed=0)
        preset = dataclasses.replace(preset, frames=CachedFrameSource(args.cache))
        out.append(("scannet preset (147k vertices)", preset, FrameCacheSegmenter(args.cache)))
    if "format" in args.scenes:
        root = scene_folder(args.scene_root, (480, 640), args.scene_stride)
        info = write_scannet_format_scene(root, (480, 640), args.scene_stride)
        overrides = scannet_overrides(root, info["scene"])
        with _live_config():
            cfg = _compose_live(overrides, args.experiment)
        scannet = instantiate(cfg.dataset).load_scene(info["scene"])
        out.append(("ScanNet-format (98k vertices)", scannet, instantiate(cfg.segmenter)))
    return out


def _rss_gb() -> float:
    """The process's anonymous resident memory now (Linux ``RssAnon``), GB: what it allocated,
    without the pages of memory-mapped files (the frame cache's frames, read once each)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def plot_rss(rows: list[dict], path: Path) -> None:
    """A PNG of resident memory against frames, one line per row (PIL only: no matplotlib)."""
    from PIL import Image, ImageDraw

    w, h, m = 720, 360, 48
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    top = max(max(r["rss_gb"]) for r in rows) * 1.1
    frames = max(len(r["rss_gb"]) for r in rows)
    d.line([(m, m // 2), (m, h - m), (w - m // 2, h - m)], fill="black")
    for t in range(5):
        y = h - m - (h - 1.5 * m) * t / 4
        d.text((4, y - 6), f"{top * t / 4:.1f}", fill="black")
    d.text((m, h - m + 8), "0", fill="black")
    d.text((w - m - 30, h - m + 8), f"{frames} frames", fill="black")
    d.text((m + 6, 4), "anonymous resident memory (GB) against frames added", fill="black")
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
    for j, r in enumerate(rows):
        xs = [m + (w - 1.5 * m) * i / max(frames - 1, 1) for i in range(len(r["rss_gb"]))]
        ys = [h - m - (h - 1.5 * m) * v / top for v in r["rss_gb"]]
        d.line(list(zip(xs, ys)), fill=colours[j % len(colours)], width=2)
        y = h - m - 14 * (len(rows) - j) - 6  # the legend low on the right, under the lines
        load = r.get("load", {}).get("processes", 0)
        label = f"{r['scene']}, {r['mode']}" + (f", load {load}" if load else "")
        d.text((w - 300, y), label, fill=colours[j % len(colours)])
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


MODES = {
    "prior": [],
    "no prior": ["experiment=live_no_prior"],
    "no prior cloud": ["experiment=live_no_prior_cloud"],
}
"""The scene modes: the scene's mesh as the prior, or the cloud grown from the frames with a mesh
fused beside it (``conf/experiment/live_no_prior.yaml``), or the map on the grown cloud itself
(``live_no_prior_cloud``: felzenszwalb_cloud superpoints)."""


def _stream(
    cfg, scene, segmenter, every: int, prior: bool, device: str, max_frames: int | None = None
) -> dict:
    from ovmap.live.cli import live_mapper

    def mapper():  # as ovmap-live builds it: no prior, the cloud and the mesh grown beside it
        return live_mapper(cfg, scene if prior else None)

    warm = mapper()  # numba kernels load once
    for i in range(4):
        warm.add(scene.frames[i], segmenter(scene.frames[i]))
    warm.snapshot()
    del warm
    live = mapper()
    n = len(scene.frames) if max_frames is None else min(len(scene.frames), max_frames)
    latency, snapshots, rss, points, held = [], [], [], [], []
    for i in range(n):
        frame = scene.frames[i]
        masks = segmenter(frame)
        if device != "cpu":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        live.add(frame, masks)
        if device != "cpu":
            torch.cuda.synchronize()
        latency.append(time.perf_counter() - t0)
        rss.append(round(_rss_gb(), 3))
        points.append(int(live.points.shape[0]))
        held.append(round(sum(live.nbytes().values()) / 2**20, 2))
        if (i + 1) % every == 0 or i == n - 1:
            t0 = time.perf_counter()
            imap = live.snapshot()
            snapshots.append(
                {
                    "frames": i + 1,
                    "seconds": round(time.perf_counter() - t0, 3),
                    "instances": imap.num_instances,
                    "points": int(imap.points.shape[0]),
                    "peak_rss_gb": round(
                        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3
                    ),
                }
            )
    ms = 1000 * np.asarray(latency)
    return {
        "frames": n,
        "add_ms": {
            "p50": round(float(np.percentile(ms, 50)), 2),
            "p95": round(float(np.percentile(ms, 95)), 2),
            "max": round(float(ms.max()), 2),
            "mean": round(float(ms.mean()), 2),
        },
        "snapshots": snapshots,
        "rss_gb": rss,
        "held_mb": held,
        "points": points,
    }


def main() -> None:
    from ovmap.testing.load import busy_load
    from ovmap.utils.threads import thread_policy, threads_arg

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--every", type=int, default=50, help="snapshot every N frames")
    tmp = Path(tempfile.gettempdir())
    parser.add_argument("--cache", type=Path, default=tmp / "ovmap_bench_scannet_s0")
    parser.add_argument("--scene-root", type=Path, default=tmp / "ovmap_bench_scannet_format")
    parser.add_argument("--device", default="cpu", help="cpu | cuda")
    parser.add_argument("--scenes", default="preset,format", help="preset and/or format")
    parser.add_argument(
        "--scene-stride", type=int, default=2, help="frames of the ScanNet-format scan kept"
    )
    parser.add_argument(
        "--modes", default="prior,no prior", help="comma-separated, of: " + ", ".join(MODES)
    )
    parser.add_argument(
        "--experiment", help="an experiment under the mode's (default: ovmap-live's own config)"
    )
    parser.add_argument("--max-frames", type=int, help="time the first N frames of each scene")
    parser.add_argument(
        "--threads", type=threads_arg, default="auto", help="auto (1) or a number, as threads="
    )
    parser.add_argument(
        "--load", type=int, nargs="+", default=[0], help="busy processes during each row"
    )
    parser.add_argument(
        "--load-seconds", type=float, default=900.0, help="a busy process's longest life"
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_live.json"
    )
    args = parser.parse_args()
    threads = thread_policy(args.threads, "live")
    rows = []
    for name, scene, segmenter in _scenes(args):
        segmenter.prepare(scene)
        for mode in [m.strip() for m in args.modes.split(",")]:
            overrides = [f"device={args.device}", *MODES[mode]]
            with _live_config():
                cfg = _compose_live(overrides, args.experiment)
            for n_load in args.load:
                with busy_load(n_load, args.load_seconds) as load:
                    row = _stream(
                        cfg,
                        scene,
                        segmenter,
                        args.every,
                        mode == "prior",
                        args.device,
                        args.max_frames,
                    )
                load.pop("pids")
                rows.append({"scene": name, "mode": mode, "load": load, "threads": threads, **row})
                r = rows[-1]
                print(
                    f"{name}, {mode}, load {n_load}: add p95 {r['add_ms']['p95']} ms",
                    file=sys.stderr,
                )
    print(
        f"{'scene':32} {'mode':>14} {'load':>4} {'thr':>3} {'frames':>6} {'add p50':>8} "
        f"{'p95':>7} {'max':>7} {'final s':>7} {'points':>8} {'RSS GB':>7} {'held MB':>8}  "
        "snapshots (frames: s)"
    )
    for r in rows:
        a = r["add_ms"]
        snaps = ", ".join(f"{s['frames']}: {s['seconds']:.2f}" for s in r["snapshots"])
        print(
            f"{r['scene']:32} {r['mode']:>14} {r['load']['processes']:>4} "
            f"{r['threads']['compute']:>3} {r['frames']:>6} {a['p50']:>8.1f} {a['p95']:>7.1f} "
            f"{a['max']:>7.1f} {r['snapshots'][-1]['seconds']:>7.3f} {r['points'][-1]:>8} "
            f"{r['rss_gb'][-1]:>7.2f} {r['held_mb'][-1]:>8.1f}  {snaps}"
        )
    report = {
        "benchmark": f"live mapping, masks given ({args.device})",
        "machine": {
            "cpu_count": os.cpu_count(),
            "cores_available": threads["cores"],
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "device": torch.cuda.get_device_name() if args.device != "cpu" else "cpu",
        },
        "threads": threads,
        "loads": args.load,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    plot = args.out.with_suffix(".rss.png")
    plot_rss(rows, plot)
    print(f"wrote {args.out} and {plot}")


def _live_config():
    from hydra import initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    return initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3")


def _compose_live(overrides: list[str], experiment: str | None = None):
    """``conf/live.yaml`` as ``ovmap-live`` runs it (the framework's pipeline), under
    ``experiment`` (e.g. ``ovmap_paper``; None = none) and the mode's experiment; nothing
    dataset-specific (the scenes come in built)."""
    from hydra import compose

    extra = [o for o in overrides if not o.startswith("experiment=")]
    experiments = [experiment] if experiment else []
    experiments += [o.split("=", 1)[1] for o in overrides if o not in extra]
    chosen = [f"experiment=[{','.join(experiments)}]"] if experiments else []
    return compose("live", [*chosen, *extra])


if __name__ == "__main__":
    main()
