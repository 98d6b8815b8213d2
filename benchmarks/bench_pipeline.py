"""Per-stage time and peak memory of the OV-MAP pipeline on the `scannet` synthetic preset.

Masks are precomputed: frames (depth, rgb, poses) and simulated masks are rendered once into a
memory-mapped frame cache, then every stage after mask generation up to the saved instance map
is timed in a fresh worker process (so its peak RSS is the pipeline's own), for growing frame
counts to show that time grows linearly with frames.

    .venv/bin/python benchmarks/bench_pipeline.py [--frames 75 150 300] [--experiment ovmap_paper]
        [--device cpu|cuda] [--out benchmarks/results/bench_pipeline.json]

With ``--device cuda`` every stage runs on the GPU (``device=cuda``) and the peak GPU memory is
reported beside the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _compose(experiment: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", [f"experiment={experiment}", *overrides])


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


def worker(
    cache: Path, seed: int, frames: int, experiment: str, out_json: Path, device: str = "cpu"
) -> None:
    """Runs the pipeline once on the cached scene and writes stage times and peak RSS."""
    import dataclasses

    import torch
    from hydra.utils import instantiate

    from ovmap.segment2d.frame_cache import CachedFrameSource, CachedSegmenter
    from ovmap.synthetic import make_synthetic_scene

    torch.set_num_threads(torch.get_num_threads())
    cfg = _compose(experiment, ["pictures=false", f"device={device}"])
    scene = make_synthetic_scene("scannet", seed=seed)
    source = CachedFrameSource(cache)
    view = source.subset(range(min(frames, len(source))))
    scene = dataclasses.replace(scene, frames=view)
    segmenter = CachedSegmenter(cache)
    pipeline = instantiate(cfg.pipeline)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    imap = pipeline.run(scene, segmenter)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        imap.save(Path(d) / "map.npz")
    t2 = time.perf_counter()
    stages = dict(imap.provenance.get("stage_seconds", {}))
    stages["save map"] = t2 - t1
    result = {
        "frames": len(view),
        "instances": imap.num_instances,
        "stage_seconds": {k: round(v, 3) for k, v in stages.items()},
        "total_seconds": round(t2 - t0, 3),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3),
        "rss_before_run_gb": round(rss_before / 2**20, 3),
        "device": device,
    }
    if device.startswith("cuda"):
        result["peak_gpu_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
        result["gpu"] = torch.cuda.get_device_name()
    out_json.write_text(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[75, 150, 300])
    parser.add_argument("--experiment", default="ovmap_paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:<i> or auto")
    parser.add_argument(
        "--cache", type=Path, default=Path(tempfile.gettempdir()) / "ovmap_bench_scannet_s0"
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_pipeline.json"
    )
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.cache, args.seed, args.worker, args.experiment, args.worker_out, args.device)
        return

    info = build_cache(args.cache, args.seed)
    print(
        f"scene {info['scene']}: {info['vertices']} vertices, {info['frames']} frames "
        f"(cache ready in {info['cache_seconds']} s: {args.cache})"
    )
    runs = []
    for n in args.frames:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = Path(f.name)
        subprocess.run(
            [
                sys.executable,
                __file__,
                "--worker",
                str(n),
                "--worker-out",
                str(out),
                "--cache",
                str(args.cache),
                "--seed",
                str(args.seed),
                "--experiment",
                args.experiment,
                "--device",
                args.device,
            ],
            check=True,
            cwd=ROOT,
        )
        runs.append(json.loads(out.read_text()))
        out.unlink()
    stages = list(runs[-1]["stage_seconds"])
    header = (
        f"{'frames':>6} "
        + " ".join(f"{s:>13}" for s in stages)
        + f" {'total s':>8} {'peak GB':>8} {'GPU GB':>7} {'K':>4}"
    )
    print(header)
    for r in runs:
        cells = " ".join(f"{r['stage_seconds'].get(s, 0.0):>13.3f}" for s in stages)
        print(
            f"{r['frames']:>6} {cells} {r['total_seconds']:>8.2f} {r['peak_rss_gb']:>8.2f} "
            f"{r.get('peak_gpu_gb', float('nan')):>7.2f} {r['instances']:>4}"
        )
    report = {
        "benchmark": "pipeline",
        "experiment": args.experiment,
        "device": args.device,
        "scene": info,
        "machine": {"cpu_count": __import__("os").cpu_count(), "python": platform.python_version()},
        "note": "load+segment = reading cached frames and masks (masks precomputed)",
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
