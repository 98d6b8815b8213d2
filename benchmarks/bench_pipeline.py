"""Masks → map: the OV-MAP pipeline per stage, beside the SAM3D and per-frame baselines.

Three tables, masks precomputed in each (2D segmentation is not timed):

1. **Side by side** (``--side-by-side``, default on): a ScanNet-format scene the benchmark
   writes itself (the ``scannet`` synthetic preset with a 3.6 cm mesh: ~98k vertices; every
   second frame: 150 frames of 640×480 depth; colour at 640×480 and at ScanNet's 1296×968 with
   its own intrinsics; simulated CropFormer-like masks as ``masks2d/<frame>.png`` + scores), read
   through ``dataset=scannet segmenter=precomputed`` exactly as a user's scene would be. In one
   worker process, on the same frames and masks: the default pipeline (``ovmap`` as the
   README's quick start runs it; the "× ovmap" column divides by it), ``experiment=ovmap_paper``
   (the paper's lift: the released unprojection with its per-mask cleanup),
   ``experiment=baseline_sam3d`` (SAM3D's released algorithm: raw depth, its own frame clouds
   and merge), ``experiment=baseline_maskclustering`` (MaskClustering's released algorithm: raw
   depth, its back-projection and ball query, view-consensus clustering, post-processing) and
   ``experiment=frame_baseline``, each after a warm-up run on 8 frames (numba's
   compiled kernels are loaded once per process; that one-off cost is reported on its own).
   Also timed: reading and decoding the frames and masks alone in one thread (what the
   read-ahead threads do beside the compute).
2. **Frames** (``--frames``): OV-MAP on the ``scannet`` preset (~147k vertices) from a
   memory-mapped frame cache, 75 / 150 / 300 frames, each in a fresh process for its peak RSS,
   to show time grows linearly with frames.
3. **Loaded** (``--load N``): the default pipeline (``conf/config.yaml`` as ``ovmap`` runs it;
   ``--load-experiment`` for another) on the 640×480 ScanNet-format scene, in one worker, quiet
   and then with N busy processes of its own spinning on arithmetic (``ovmap.testing.load``:
   bounded by a deadline and by the worker's life, stopped and reaped after the runs); the row
   records the load (processes, load average before and after, each spinner's CPU seconds).

    .venv/bin/python benchmarks/bench_pipeline.py [--frames 75 150 300] [--no-side-by-side]
        [--colour 480x640 968x1296] [--device cpu|cuda] [--repeat 3] [--threads auto]
        [--load 2] [--out benchmarks/results/bench_pipeline.json]

Threads follow the thread policy (``--threads``, as ``threads=`` of ``ovmap``: ``auto`` is the
cores, the frames read ahead counted in them; ``ovmap.utils.threads``), applied in every worker
and recorded in the JSON.

Every figure is the best of ``--repeat`` runs (other jobs on a shared machine only ever add
time). With ``--device cuda`` every stage runs on the GPU and the GPU's name and peak memory are
recorded. Prints the tables and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PIPELINES = {  # name → experiment (None: the default pipeline, conf/config.yaml as ``ovmap`` runs it)
    "ovmap": None,
    "ovmap_paper": "ovmap_paper",
    "sam3d": "baseline_sam3d",
    "maskclustering": "baseline_maskclustering",
    "frame_baseline": "frame_baseline",
}
SCENE_SEED, SCENE_SPACING = 0, 0.036  # the ScanNet-format scene (every 2nd frame by default)


def _compose(experiment: str | None, overrides: list[str]):
    """``conf/config.yaml`` under ``experiment`` (None = none: the default pipeline)."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    chosen = [f"experiment={experiment}"] if experiment else []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", [*chosen, *overrides])


def scannet_overrides(root: Path, scene: str) -> list[str]:
    """Hydra overrides that read ``scene`` of the written ScanNet-format ``root`` as a user's
    scene: every frame, its precomputed masks."""
    return [
        "dataset=scannet",
        f"dataset.root={root}",
        f"dataset.scenes=[{scene}]",
        "dataset.frame_stride=1",
        "segmenter=precomputed",
    ]


def _peak_rss_gb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3)


# ------------------------------------------------------------------ the ScanNet-format scene


def scene_folder(
    root: Path,
    colour: tuple[int, int],
    stride: int = 2,
    mesh: str = "exact",
    errors: str = "iid",
    seed: int = SCENE_SEED,
    preset: dict | None = None,
) -> Path:
    """Where the side-by-side scene of one colour size, frame stride, mesh kind, mask error
    model, generator seed and preset fields lives under ``root``."""
    name = f"colour{colour[0]}x{colour[1]}" + ("" if stride == 2 else f"_every{stride}")
    name += "" if (mesh, errors) == ("exact", "iid") else f"_{mesh}_{errors}"
    name += "".join(f"_{k}{v}" for k, v in sorted((preset or {}).items()))
    return root / (name + ("" if seed == SCENE_SEED else f"_seed{seed}"))


def write_scannet_format_scene(
    root: Path,
    colour: tuple[int, int],
    stride: int = 2,
    mesh: str = "exact",
    errors: str = "iid",
    seed: int = SCENE_SEED,
    preset: dict | None = None,
) -> dict:
    """Writes the side-by-side scene under ``root`` once (a ``done.json`` marks it complete):
    every ``stride``-th frame of the 300-frame scan of the ``scannet`` preset drawn with
    ``seed``, with the ``mesh`` kind and masks of the ``errors`` model (the speed benchmarks keep
    seed 0, the exact mesh and per-frame errors: speed follows the sizes); ``preset`` changes
    fields of the preset (e.g. ``{"fuse_drift": 0.0}``)."""
    import numpy as np
    import torch
    from PIL import Image

    from ovmap.data.imageio import scale_intrinsics
    from ovmap.data.types import Frame, FrameSource
    from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
    from ovmap.testing.writers import write_scannet_scene, write_scene_masks

    done = root / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    fields = {"spacing": SCENE_SPACING, **(preset or {})}
    scene = make_synthetic_scene("scannet", seed=seed, mesh=mesh, **fields)

    class Resized(FrameSource):  # colour resized to ``colour`` with its own intrinsics
        def __len__(self) -> int:
            return len(scene.frames)

        def load(self, i: int) -> Frame:
            f = scene.frames[i]
            if tuple(colour) == f.image_size:
                return f
            img = Image.fromarray(f.rgb.numpy()).resize((colour[1], colour[0]), Image.BILINEAR)
            K = scale_intrinsics(f.K, f.image_size, colour)
            rgb = torch.from_numpy(np.asarray(img).copy())
            return Frame(rgb, f.depth, f.K, f.cam_to_world, f.index, f.name, K, f.instance_ids)

        def poses(self):
            return scene.frames.poses()

        def intrinsics(self):
            return scene.frames.intrinsics()

    resized = dataclasses.replace(scene, frames=Resized())  # superpoints and meta kept
    folder = write_scannet_scene(resized, root, stride_written=stride)
    write_scene_masks(resized, folder, SimulatedSegmenter(errors=errors), stride)
    info = {
        "scene": scene.name,
        "layout": "ScanNet (SensReader export + masks2d/)",
        "vertices": scene.num_points,
        "frames": len(range(0, len(resized.frames), stride)),
        "depth_size": list(scene.frames[0].image_size),
        "colour_size": list(colour),
        "write_seconds": round(time.perf_counter() - t0, 1),
    }
    done.write_text(json.dumps(info))
    return info


def read_scannet_format_scene(
    root: Path,
    stride: int = 2,
    mesh: str = "exact",
    errors: str = "iid",
    seed: int = SCENE_SEED,
    preset: dict | None = None,
    colour: tuple[int, int] = (480, 640),
):
    """The side-by-side scene of these settings as a user reads it: written once under
    ``root`` (``scene_folder``, ``write_scannet_format_scene``), then loaded through
    ``dataset=scannet segmenter=precomputed``. Returns (scene, its segmenter, the write info)."""
    from hydra.utils import instantiate

    fields = (colour, stride, mesh, errors, seed, preset)
    folder = scene_folder(root, *fields)
    info = write_scannet_format_scene(folder, *fields)
    cfg = _compose("ovmap_paper", scannet_overrides(folder, info["scene"]))
    scene = instantiate(cfg.dataset).load_scene(info["scene"])
    return scene, instantiate(cfg.segmenter), info


def side_by_side_worker(root: Path, name: str, device: str, repeat: int, out: Path) -> None:
    """Times the pipelines (``PIPELINES``) on the written scene in this one process."""
    import torch
    from hydra.utils import instantiate

    overrides = [*scannet_overrides(root, name), "pictures=false", f"device={device}"]
    dataset = instantiate(_compose("ovmap_paper", overrides).dataset)
    scene = dataset.load_scene(name)
    warm = dataclasses.replace(scene, frames=scene.frames.subset(range(8)))
    results = {}
    start = time.perf_counter()
    for experiment in PIPELINES.values():  # warm-up: numba kernels load once per process
        cfg = _compose(experiment, overrides)
        instantiate(cfg.pipeline).run(warm, instantiate(cfg.segmenter))
    warm_s = time.perf_counter() - start
    from ovmap.pipeline import iter_frame_batches

    decode = None  # reading and decoding frames and masks alone, in this thread (one core)
    for _ in range(repeat):
        segmenter = instantiate(_compose("ovmap_paper", overrides).segmenter)
        t0 = time.perf_counter()
        for _batch in iter_frame_batches(scene, segmenter, 8, workers=0):
            pass
        took = time.perf_counter() - t0
        decode = took if decode is None else min(decode, took)
    for key, experiment in PIPELINES.items():
        cfg = _compose(experiment, overrides)
        best = None
        for _ in range(repeat):
            pipeline, segmenter = instantiate(cfg.pipeline), instantiate(cfg.segmenter)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            imap = pipeline.run(scene, segmenter)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            total = time.perf_counter() - t0
            if best is None or total < best["total_seconds"]:
                stages = imap.provenance.get("stage_seconds", {})
                best = {
                    "experiment": experiment or "(default)",
                    "total_seconds": round(total, 3),
                    "stage_seconds": {k: round(v, 3) for k, v in stages.items()},
                    "instances": imap.num_instances,
                }
        best["peak_rss_gb_so_far"] = _peak_rss_gb()
        results[key] = best
    report = {
        "warmup_seconds": round(warm_s, 2),
        "decode_ms_per_frame": round(1000 * decode / len(scene.frames), 2),
        "pipelines": results,
        "device": device,
    }
    if device.startswith("cuda"):
        report["gpu"] = torch.cuda.get_device_name()
        report["peak_gpu_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
    out.write_text(json.dumps(report))


def loaded_worker(
    root: Path,
    name: str,
    device: str,
    repeat: int,
    load: int,
    experiment: str | None,
    out: Path,
) -> None:
    """Times one pipeline on the written scene in this process, quiet and then under ``load``
    busy processes (``ovmap.testing.load.busy_load``), ``repeat`` runs each."""
    import statistics

    from hydra.utils import instantiate

    from ovmap.testing.load import busy_load

    overrides = [*scannet_overrides(root, name), "pictures=false", f"device={device}"]
    cfg = _compose(experiment, overrides)
    scene = instantiate(cfg.dataset).load_scene(name)
    warm = dataclasses.replace(scene, frames=scene.frames.subset(range(8)))
    instantiate(cfg.pipeline).run(warm, instantiate(cfg.segmenter))  # numba kernels load once

    def runs() -> dict:
        seconds = []
        for _ in range(repeat):
            pipeline, segmenter = instantiate(cfg.pipeline), instantiate(cfg.segmenter)
            t0 = time.perf_counter()
            imap = pipeline.run(scene, segmenter)
            seconds.append(round(time.perf_counter() - t0, 3))
        return {
            "best_seconds": min(seconds),
            "median_seconds": round(statistics.median(seconds), 3),
            "seconds": seconds,
            "instances": imap.num_instances,
        }

    quiet = runs()
    with busy_load(load) as record:
        loaded = runs()
    record.pop("pids")
    report = {"experiment": experiment, "quiet": quiet, "loaded": loaded, "load": record}
    out.write_text(json.dumps(report))


# ------------------------------------------------------------------- frames on the preset


def build_cache(cache: Path, seed: int) -> dict:
    """Renders the scannet-preset scene's frames and masks once into ``cache``."""
    from hydra.utils import instantiate

    from ovmap.segment2d.frame_cache import write_frame_cache
    from ovmap.synthetic import make_synthetic_scene

    t0 = time.perf_counter()
    scene = make_synthetic_scene("scannet", seed=seed)
    segmenter = instantiate(_compose("ovmap_paper", []).segmenter)
    if not (cache / "meta.json").is_file():
        write_frame_cache(scene, cache, segmenter)
    return {
        "scene": scene.name,
        "vertices": scene.num_points,
        "frames": len(scene.frames),
        "cache_seconds": round(time.perf_counter() - t0, 2),
    }


def frames_worker(
    cache: Path, seed: int, frames: int, experiment: str, out: Path, device: str, repeat: int
) -> None:
    """Runs the pipeline on the cached scene and writes stage times and peak RSS."""
    import torch
    from hydra.utils import instantiate

    from ovmap.segment2d.frame_cache import CachedFrameSource, FrameCacheSegmenter
    from ovmap.synthetic import make_synthetic_scene

    cfg = _compose(experiment, ["pictures=false", f"device={device}"])
    scene = make_synthetic_scene("scannet", seed=seed)
    source = CachedFrameSource(cache)
    view = source.subset(range(min(frames, len(source))))
    scene = dataclasses.replace(scene, frames=view)
    warm = dataclasses.replace(scene, frames=source.subset(range(8)))
    t0 = time.perf_counter()
    instantiate(cfg.pipeline).run(warm, FrameCacheSegmenter(cache))  # numba kernels load once
    warm_s = time.perf_counter() - t0
    rss_before = _peak_rss_gb()
    best = None
    for _ in range(repeat):
        pipeline = instantiate(cfg.pipeline)
        t0 = time.perf_counter()
        imap = pipeline.run(scene, FrameCacheSegmenter(cache))
        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            imap.save(Path(d) / "map.npz")
        t2 = time.perf_counter()
        if best is None or t2 - t0 < best["total_seconds"]:
            stages = dict(imap.provenance.get("stage_seconds", {}))
            stages["save map"] = t2 - t1
            best = {
                "frames": len(view),
                "instances": imap.num_instances,
                "stage_seconds": {k: round(v, 3) for k, v in stages.items()},
                "total_seconds": round(t2 - t0, 3),
            }
    best |= {
        "peak_rss_gb": _peak_rss_gb(),
        "rss_before_run_gb": rss_before,
        "warmup_seconds": round(warm_s, 2),
        "device": device,
    }
    if device.startswith("cuda"):
        best["peak_gpu_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
        best["gpu"] = torch.cuda.get_device_name()
    out.write_text(json.dumps(best))


# -------------------------------------------------------------------------------- main


def _run_worker(args: list[str]) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = Path(f.name)
    try:
        subprocess.run([sys.executable, __file__, *args, "--worker-out", str(out)], check=True)
        return json.loads(out.read_text())
    finally:
        out.unlink(missing_ok=True)


def _side_by_side_table(rows: list[dict]) -> None:
    stages = ["load+segment", "depth", "lift", "frame_clouds", "merge", "transfer"]
    stages += ["keep best", "superpoints", "vote", "postprocess", "backproject"]
    stages += ["cluster+postprocess"]
    print(
        f"{'colour':>9} {'pipeline':>14} "
        + " ".join(f"{s[:12]:>12}" for s in stages)
        + f" {'total s':>8} {'× ovmap':>8} {'K':>4}"
    )
    for row in rows:
        base = row["pipelines"]["ovmap"]["total_seconds"]
        for key, r in row["pipelines"].items():
            cells = " ".join(
                f"{r['stage_seconds'][s]:>12.3f}" if s in r["stage_seconds"] else f"{'-':>12}"
                for s in stages
            )
            print(
                f"{row['colour']:>9} {key:>14} {cells} {r['total_seconds']:>8.2f} "
                f"{r['total_seconds'] / base:>8.2f} {r['instances']:>4}"
            )
        print(
            f"{'':>9} reading + decoding depth and masks alone, one thread: "
            f"{row['decode_ms_per_frame']} ms a frame (the pipelines read ahead in two threads; "
            f"load+segment is what their compute waited); numba kernels loaded in the warm-up: "
            f"{row['warmup_seconds']} s"
        )


def _worker(args) -> None:
    """Runs the worker ``args.worker`` names; it writes its JSON to ``args.worker_out``."""
    if args.worker == "frames":
        frames_worker(
            args.cache,
            args.seed,
            args.worker_frames,
            args.experiment,
            args.worker_out,
            args.device,
            args.repeat,
        )
    elif args.worker == "side":
        side_by_side_worker(
            args.worker_root, args.worker_scene, args.device, args.repeat, args.worker_out
        )
    else:
        loaded_worker(
            args.worker_root,
            args.worker_scene,
            args.device,
            args.repeat,
            args.load,
            args.load_experiment,
            args.worker_out,
        )


def main() -> None:
    from ovmap.utils.threads import thread_policy, threads_arg

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, nargs="*", default=[75, 150, 300])
    parser.add_argument("--side-by-side", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--colour", nargs="+", default=["480x640", "968x1296"], help="HxW")
    parser.add_argument("--experiment", default="ovmap_paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:<i> or auto")
    parser.add_argument(
        "--threads", type=threads_arg, default="auto", help="auto (the cores) or a number"
    )
    parser.add_argument(
        "--load", type=int, default=0, help="busy processes of the loaded row (0 = no row)"
    )
    parser.add_argument(
        "--load-experiment", help="the loaded row's experiment (default: none, ovmap's own)"
    )
    tmp = Path(tempfile.gettempdir())
    parser.add_argument("--cache", type=Path, default=tmp / "ovmap_bench_scannet_s0")
    parser.add_argument("--scene-root", type=Path, default=tmp / "ovmap_bench_scannet_format")
    parser.add_argument("--scene-stride", type=int, default=2, help="frames of the scan kept")
    parser.add_argument(
        "--write-scene", action="store_true", help="only write the side-by-side scenes"
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_pipeline.json"
    )
    parser.add_argument("--worker", choices=["frames", "side", "loaded"], help=argparse.SUPPRESS)
    parser.add_argument("--worker-frames", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--worker-root", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--worker-scene", help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    threads = thread_policy(args.threads, "ovmap")  # in every worker too
    if args.worker is not None:
        _worker(args)
        done = json.loads(args.worker_out.read_text())
        args.worker_out.write_text(json.dumps({**done, "threads": threads}))
        return

    import torch

    report: dict = {
        "benchmark": "pipeline",
        "device": args.device,
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "threads": threads,
        "repeat": args.repeat,
    }
    common = ["--device", args.device, "--repeat", str(args.repeat), "--threads", str(args.threads)]
    if args.side_by_side:
        rows = []
        for colour in args.colour:
            hw = tuple(int(x) for x in colour.lower().split("x"))
            root = scene_folder(args.scene_root, hw, args.scene_stride)
            info = write_scannet_format_scene(root, hw, args.scene_stride)
            if args.write_scene:
                print(f"wrote {root}: {info}")
                continue
            print(
                f"scene {info['scene']} (ScanNet layout, {root}): {info['vertices']} vertices, "
                f"{info['frames']} frames, depth {info['depth_size']}, colour {info['colour_size']}"
            )
            run = _run_worker(
                [
                    *("--worker", "side", "--worker-root", str(root)),
                    *("--worker-scene", info["scene"], *common),
                ]
            )
            rows.append({"colour": f"{hw[1]}x{hw[0]}", "scene": info, **run})
        if args.write_scene:
            return
        _side_by_side_table(rows)
        report["side_by_side"] = rows
    if args.frames:
        info = build_cache(args.cache, args.seed)
        print(
            f"scene {info['scene']} (frame cache {args.cache}): {info['vertices']} vertices, "
            f"{info['frames']} frames"
        )
        runs = []
        for n in args.frames:
            runs.append(
                _run_worker(
                    [
                        *("--worker", "frames", "--worker-frames", str(n)),
                        *("--cache", str(args.cache), "--seed", str(args.seed)),
                        *("--experiment", args.experiment, *common),
                    ]
                )
            )
        stages = list(runs[-1]["stage_seconds"])
        print(
            f"{'frames':>6} "
            + " ".join(f"{s[:12]:>12}" for s in stages)
            + f" {'total s':>8} {'ms/frame':>8} {'peak GB':>8} {'K':>4}"
        )
        for r in runs:
            cells = " ".join(f"{r['stage_seconds'].get(s, 0.0):>12.3f}" for s in stages)
            print(
                f"{r['frames']:>6} {cells} {r['total_seconds']:>8.2f} "
                f"{1000 * r['total_seconds'] / r['frames']:>8.1f} {r['peak_rss_gb']:>8.2f} "
                f"{r['instances']:>4}"
            )
        report["frames"] = {"experiment": args.experiment, "scene": info, "runs": runs}
    if args.load:
        report["loaded"] = _loaded_row(args, common)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


def _loaded_row(args, common: list[str]) -> dict:
    """The default pipeline (or ``--load-experiment``) on the 640×480 ScanNet-format scene,
    quiet and under ``--load`` busy processes, in one worker; prints its row."""
    hw = (480, 640)
    root = scene_folder(args.scene_root, hw, args.scene_stride)
    info = write_scannet_format_scene(root, hw, args.scene_stride)
    run = _run_worker(
        [
            *("--worker", "loaded", "--worker-root", str(root)),
            *("--worker-scene", info["scene"], "--load", str(args.load), *common),
            *(["--load-experiment", args.load_experiment] if args.load_experiment else []),
        ]
    )
    q, ld, t = run["quiet"], run["loaded"], run["threads"]
    print(
        f"{run['experiment'] or 'default pipeline'}, {info['scene']} 640x480, "
        f"{t['compute']} compute + {t['read_ahead']} read-ahead thread(s): quiet "
        f"{q['best_seconds']:.2f} s (median {q['median_seconds']:.2f}), under "
        f"{args.load} busy processes {ld['best_seconds']:.2f} s (median "
        f"{ld['median_seconds']:.2f}, ×{ld['median_seconds'] / q['median_seconds']:.2f}); "
        f"load average {run['load']['loadavg_before'][0]} → {run['load']['loadavg_after'][0]}"
    )
    return {"colour": "640x480", "scene": info, **run}


if __name__ == "__main__":
    main()
