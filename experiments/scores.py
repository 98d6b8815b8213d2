"""Instance confidences (issue 16): class-agnostic AP of the paper's pipeline with each `score=`
method, with noisy (the simulated CropFormer-like) and perfect 2D masks, over several seeds of
the synthetic presets.

Every method is scored from one run's evidence per scene (``ScoreStage.last_support`` of a
``score=detection`` run, which also collects the frames' visibility, through
``ovmap.stages.score.scores_of``, the function the stage itself returns): the maps of the methods
differ only in their scores, so one run gives them all. The ranking is the evaluator's
(``eval.uniform_scores=false``); ``uniform`` is the paper's evaluation.

`support` was chosen on `default` seeds 0–2 and `tiny` seeds 0–1 (marked * in the table); the
other scenes are held out.

    .venv/bin/python experiments/scores.py --scenes default:0 default:1 default:2 tiny:0 tiny:1 \\
        default:3 default:4 default:5 tiny:2 tiny:3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from ovmap.compare import scene_ap  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.stages.score import SCORE_METHODS, scores_of  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.utils.io import write_results  # noqa: E402

CHOSEN_ON = {"default:0", "default:1", "default:2", "tiny:0", "tiny:1"}


def _run(preset: str, seed: int, perfect: bool) -> dict[str, float]:
    scene = make_synthetic_scene(preset, seed=seed)
    overrides = ["experiment=ovmap_paper", f"dataset.preset={preset}", "score=detection"]
    if perfect:
        overrides.append("segmenter.noise=0")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides)
    pipeline = instantiate(cfg.pipeline)
    imap = pipeline.run(scene, instantiate(cfg.segmenter))
    support = pipeline.score.last_support
    gt = scene.gt.instance_ids
    out = {}
    for method in SCORE_METHODS:
        scores = scores_of(support, method)
        out[method] = round(100 * scene_ap(imap.point_instance, gt, scores, scene.name)["ap"], 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=sorted(CHOSEN_ON))
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = parser.parse_args()
    register_configs()
    rows = []
    for spec in args.scenes:
        preset, seed = spec.split(":")
        for perfect in (False, True):
            ap = _run(preset, int(seed), perfect)
            rows.append({"scene": spec, "masks": "perfect" if perfect else "noisy", "ap": ap})
            print(spec, "perfect" if perfect else "noisy", ap, file=sys.stderr, flush=True)
    write_results(
        args.out,
        "scores",
        rows,
        _markdown(rows),
        "Class-agnostic AP (%) of `experiment=ovmap_paper` with each `score=` method "
        "(`experiments/scores.py`); * = a scene `support` was chosen on.",
    )


def _mean(rows: list[dict], method: str) -> float:
    return sum(r["ap"][method] for r in rows) / max(len(rows), 1)


def _markdown(rows: list[dict]) -> str:
    head = "| scene | masks | " + " | ".join(SCORE_METHODS) + " |\n"
    head += "| --- " * (2 + len(SCORE_METHODS)) + "|\n"
    lines = []
    for r in rows:
        mark = "*" if r["scene"] in CHOSEN_ON else ""
        cells = " | ".join(str(r["ap"][m]) for m in SCORE_METHODS)
        lines.append(f"| {r['scene']}{mark} | {r['masks']} | {cells} |")
    for masks in ("noisy", "perfect"):
        for label, keep in (("chosen on", True), ("held out", False)):
            sel = [r for r in rows if r["masks"] == masks and (r["scene"] in CHOSEN_ON) == keep]
            if sel:
                cells = " | ".join(f"{_mean(sel, m):.1f}" for m in SCORE_METHODS)
                lines.append(f"| mean, {label} ({len(sel)}) | {masks} | {cells} |")
    noisy = [r for r in rows if r["masks"] == "noisy"]
    perfect = [r for r in rows if r["masks"] == "perfect"]
    if noisy and perfect:
        best_perfect = max(_mean(perfect, m) for m in SCORE_METHODS)
        cells = " | ".join(f"{100 * _mean(noisy, m) / best_perfect:.0f} %" for m in SCORE_METHODS)
        lines.append(f"| noisy as a share of the best perfect-mask mean | all | {cells} |")
    return head + "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
