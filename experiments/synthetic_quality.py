"""Class-agnostic AP of OV-MAP, its ablations and the SAM3D rule on a suite of synthetic scenes.

Each scene's frames and simulated masks (default noise, sensor artefacts on) are rendered once into
a frame cache, so every configuration sees exactly the same inputs. Prints markdown tables and
writes JSON + markdown next to this file (``experiments/results/``).

    .venv/bin/python experiments/synthetic_quality.py --seeds 0 1 2 --preset default
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from eval import evaluate, get_benchmark  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.data.cache import CachedFrameSource, CachedSegmenter, write_frame_cache  # noqa: E402
from ovmap.data.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.run import eval_scene_of  # noqa: E402

CONFIGS = {
    "ovmap_paper": ["experiment=ovmap_paper"],
    "baseline_sam3d": ["experiment=baseline_sam3d"],
    "ovmap_with_sam3d_ratio": ["experiment=ovmap_with_sam3d_ratio"],
    "abl_no_superpoints": ["experiment=abl_no_superpoints"],
    "abl_depth_raw": ["experiment=abl_depth_raw"],
    "abl_depth_synthetic": ["experiment=abl_depth_synthetic"],
    "abl_depth_supplemented": ["experiment=abl_depth_supplemented"],
    "frame_baseline": ["experiment=frame_baseline"],
}
THRESHOLDS = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides)


def _scenes(preset: str, seeds: list[int], cache_root: Path):
    segmenter = instantiate(_compose([]).segmenter)
    out = []
    for seed in seeds:
        scene = make_synthetic_scene(preset, seed=seed)
        key = hashlib.sha1(segmenter.cache_key().encode()).hexdigest()[:10]
        folder = cache_root / f"{scene.name}_{key}"
        if not (folder / "meta.json").is_file():
            t0 = time.perf_counter()
            write_frame_cache(scene, folder, segmenter)
            print(
                f"cached {scene.name}: {len(scene.frames)} frames in {time.perf_counter() - t0:.1f} s"
            )
        out.append(
            (dataclasses.replace(scene, frames=CachedFrameSource(folder)), CachedSegmenter(folder))
        )
    return out


def score(overrides: list[str], scenes) -> dict:
    cfg = _compose(overrides)
    pipeline = instantiate(cfg.pipeline)
    t0 = time.perf_counter()

    def gen():
        for scene, segmenter in scenes:
            imap = pipeline.run(scene, segmenter)
            yield eval_scene_of(imap, scene.gt.instance_ids, cfg.eval.uniform_scores)

    result = evaluate(gen(), get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)).summary()
    return {
        "ap": result["ap"],
        "ap50": result["ap50"],
        "ap25": result["ap25"],
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _row(name: str, m: dict) -> str:
    return f"| {name} | {100 * m['ap']:.1f} | {100 * m['ap50']:.1f} | {100 * m['ap25']:.1f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--cache", type=Path, default=Path(tempfile.gettempdir()) / "ovmap_quality_cache"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--no-sweep", action="store_true")
    args = parser.parse_args()
    register_configs()
    scenes = _scenes(args.preset, args.seeds, args.cache)
    results = {"preset": args.preset, "seeds": args.seeds, "configs": {}, "merge_threshold": {}}
    lines = [
        f"Synthetic `{args.preset}` scenes, seeds {args.seeds}; class-agnostic AP (%), scores 1.0.",
        "",
        "| config | AP | AP50 | AP25 |",
        "| --- | --- | --- | --- |",
    ]
    for name, overrides in CONFIGS.items():
        m = score(overrides, scenes)
        results["configs"][name] = m
        lines.append(_row(name, m))
        print(lines[-1], f"({m['seconds']} s)", flush=True)
    if not args.no_sweep:
        lines += [
            "",
            "OR-threshold sweep (`experiment=ovmap_paper sweep=merge_threshold`):",
            "",
            "| threshold | AP | AP50 | AP25 |",
            "| --- | --- | --- | --- |",
        ]
        for t in THRESHOLDS:
            m = score(["experiment=ovmap_paper", f"merge.threshold={t}"], scenes)
            results["merge_threshold"][str(t)] = m
            lines.append(_row(str(t), m))
            print(lines[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"synthetic_quality_{args.preset}.json").write_text(
        json.dumps(results, indent=2) + "\n"
    )
    (args.out / f"synthetic_quality_{args.preset}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
