"""Speed of eval/: evaluate() on random ScanNet200-sized scenes, and benchmark-format file I/O."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere in the repo

from eval import EvalScene, evaluate, get_benchmark
from eval.io import atomic_write_bytes, load_scene_from_files, write_ids_txt, write_predictions
from eval.protocol import evaluate_matches, match_scene

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_eval.json"


def random_scene(rng: np.random.Generator, name: str, n: int, p: int, class_ids) -> EvalScene:
    """A scene of N vertices: ~60 GT instances (+ void), P predictions (noisy copies and blobs)."""
    sizes = rng.integers(200, 2 * n // 60, size=60)
    values = rng.choice(class_ids, size=60) * 1000 + np.arange(1, 61)
    values[rng.random(60) < 0.1] = 0  # unannotated
    gt = np.repeat(values, sizes)[:n]
    gt = np.concatenate([gt, np.zeros(n - gt.shape[0], dtype=gt.dtype)])[rng.permutation(n)]
    instances = np.unique(gt[gt > 0])
    masks = np.zeros((p, n), dtype=bool)
    labels = rng.choice(class_ids, size=p)
    for i in range(p):
        if rng.random() < 0.7:  # a noisy copy of a GT instance
            target = rng.choice(instances)
            masks[i] = (gt == target) ^ (rng.random(n) < rng.choice([0.0, 0.002, 0.01]))
            if rng.random() < 0.7:
                labels[i] = target // 1000
        else:  # a random blob
            start = int(rng.integers(0, n - 5000))
            masks[i, start : start + int(rng.integers(100, 5000))] = True
    return EvalScene(name, gt.astype(np.int64), masks, labels, rng.random(p))


def _best(times: list[float]) -> dict:
    return {"min_s": min(times), "median_s": statistics.median(times), "runs": len(times)}


def time_evaluate(scenes: list[EvalScene], bench, repeats: int) -> dict:
    totals, match_times, score_times = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = evaluate(scenes, bench)
        totals.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        matches = [
            match_scene(s.gt_ids, s.pred_masks, s.pred_labels, s.pred_scores, bench.class_ids)
            for s in scenes
        ]
        match_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        evaluate_matches(matches, bench.class_ids)
        score_times.append(time.perf_counter() - t0)
    return {
        "evaluate": _best(totals),
        "match_scenes": _best(match_times),
        "evaluate_matches": _best(score_times),
        "summary_ap": result.summary()["ap"],
    }


def time_io(scenes: list[EvalScene]) -> dict:
    writes, reads, sizes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "gt").mkdir()
        for s in scenes:
            t0 = time.perf_counter()
            write_ids_txt(root / "gt" / f"{s.name}.txt", s.gt_ids)
            write_predictions(root / "pred", s.name, s.pred_masks, s.pred_labels, s.pred_scores)
            writes.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            loaded = load_scene_from_files(
                root / "gt" / f"{s.name}.txt", root / "pred" / f"{s.name}.txt", s.name
            )
            reads.append(time.perf_counter() - t0)
            assert np.array_equal(loaded.pred_masks, s.pred_masks)
        sizes = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / len(scenes)
    return {
        "scenes": len(scenes),
        "write_per_scene_s": writes,
        "read_per_scene_s": reads,
        "bytes_per_scene": int(sizes),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--vertices", type=int, default=150_000)
    parser.add_argument("--predictions", type=int, default=100)
    parser.add_argument("--io-scenes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)

    bench = get_benchmark("scannet200")
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    scenes = [
        random_scene(rng, f"scene{i:04d}_00", args.vertices, args.predictions, bench.class_ids)
        for i in range(args.scenes)
    ]
    build_s = time.perf_counter() - t0
    results = {
        "config": vars(args) | {"out": str(args.out), "benchmark": bench.name},
        "environment": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
        },
        "build_scenes_s": build_s,
        "evaluate": time_evaluate(scenes, bench, args.repeats),
        "io": time_io(scenes[: args.io_scenes]),
    }
    ev, io = results["evaluate"], results["io"]
    rows = [
        (f"evaluate() {args.scenes} scenes", ev["evaluate"]["min_s"], ev["evaluate"]["median_s"]),
        ("  match_scene, all scenes", ev["match_scenes"]["min_s"], ev["match_scenes"]["median_s"]),
        ("  evaluate_matches", ev["evaluate_matches"]["min_s"], ev["evaluate_matches"]["median_s"]),
        (
            "write one scene (GT + masks)",
            min(io["write_per_scene_s"]),
            statistics.median(io["write_per_scene_s"]),
        ),
        (
            "read one scene (GT + masks)",
            min(io["read_per_scene_s"]),
            statistics.median(io["read_per_scene_s"]),
        ),
    ]
    print(
        f"{args.scenes} scenes x {args.vertices} vertices x {args.predictions} predictions "
        f"(seed {args.seed}, {args.repeats} runs; I/O on {io['scenes']} scenes, "
        f"{io['bytes_per_scene'] / 1e6:.1f} MB each)"
    )
    print(f"{'step':<34} {'min s':>8} {'median s':>9}")
    for label, best, median in rows:
        print(f"{label:<34} {best:>8.3f} {median:>9.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, (json.dumps(results, indent=2) + "\n").encode())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
