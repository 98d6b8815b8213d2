"""Instance confidences (issue 16): class-agnostic AP of `experiment=ovmap_paper` and
`experiment=ovmap_plus` with each `score.method`, with noisy (the simulated CropFormer-like)
and perfect 2D masks, over several seeds of the synthetic presets and over ScanNet-format
scenes written by the tests' writer.

Every method is scored from one run's evidence per scene and experiment
(``ScoreStage.last_support`` of a ``score.method=detection`` run, which also collects the frames'
visibility, through ``ovmap.stages.score.scores_of``, the function the stage itself returns):
the maps of the methods differ only in their scores, so one run gives them all. The ranking is
the evaluator's (``eval.uniform_scores=false``); ``uniform`` is the paper's evaluation. The
``oracle`` column is no ``score.method``: it ranks each instance by its IoU with its best GT
instance, which needs the ground truth — near the best any score can do on that map, so
``oracle`` − ``support_retention`` is what ranking could still gain and perfect − noisy under ``oracle`` is
what the noisy masks cost the instances themselves.

Scenes: ``<preset>:<seed>`` is a synthetic scene in memory (``dataset=synthetic``);
``scannet-format:<seed>`` is the ``scannet`` preset (seed, 3.6 cm mesh, every 2nd of its 300
frames) written in ScanNet's layout with its simulated masks — noisy and perfect — as
precomputed masks (``ovmap.testing.writers``: ``write_scannet_scene``, ``write_scene_masks``)
and read back through ``dataset=scannet segmenter=precomputed`` as a user's scene would be
(GT from the written aggregation). They are written once under ``--scannet-root``.

`support`, `support_retention` and ovmap_plus's merge threshold were chosen on `default` seeds
0–2 and `tiny` seeds 0–1 (marked * in the table); every other scene is held out.

    .venv/bin/python experiments/scores.py                        # reconstructed, consistent
    .venv/bin/python experiments/scores.py --errors iid           # per-frame errors
    .venv/bin/python experiments/scores.py --mesh exact --errors iid --stem scores   # issue 16's

Results go to ``experiments/results/<stem>.{md,json}``, by default ``scores_<mesh>_<errors>``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from ovmap.compare import compare_instances, scene_ap  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.stages.score import SCORE_METHODS, scores_of  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.utils.io import write_results  # noqa: E402

CHOSEN_ON = {"default:0", "default:1", "default:2", "tiny:0", "tiny:1"}
SYNTHETIC = [
    *sorted(CHOSEN_ON),
    "default:3",
    "default:4",
    "default:5",
    "tiny:2",
    "tiny:3",
]
SCANNET_FORMAT = ["scannet-format:0", "scannet-format:1"]
EXPERIMENTS = ("ovmap_paper", "ovmap_plus", "ovmap_plus_consensus")
OWN_SCORE = {
    "ovmap_paper": "uniform",
    "ovmap_plus": "support_retention",
    "ovmap_plus_consensus": "support_retention",
}
"""The score each experiment ranks by itself (the paper: 1.0 each)."""
MASK_FOLDERS = {"noisy": "masks2d", "perfect": "masks2d_perfect"}
COLUMNS = (*SCORE_METHODS, "oracle")
"""The table's columns: every ``score.method``, then the GT-ranked ceiling (``oracle_scores``)."""
SCANNET_PRESET = "scannet"
SCANNET_OVERRIDES = {"spacing": 0.036}  # ~98k vertices, as benchmarks/bench_pipeline.py's scene
SCANNET_STRIDE = 2


def write_scannet_format(root: Path, seed: int, mesh: str, errors: str) -> str:
    """Writes the ``scannet`` preset's scene ``seed`` (with the ``mesh`` kind) in ScanNet's
    layout under ``root`` with noisy and perfect precomputed masks of the ``errors`` model,
    once (``<scene>.done`` marks it complete); returns the scene's name."""
    from ovmap.synthetic import SimulatedSegmenter
    from ovmap.testing.writers import write_scannet_scene, write_scene_masks

    root = root / f"{mesh}_{errors}"
    scene = make_synthetic_scene(SCANNET_PRESET, seed=seed, mesh=mesh, **SCANNET_OVERRIDES)
    done = root / f"{scene.name}.done"
    if done.is_file():
        return scene.name
    t0 = time.perf_counter()
    folder = write_scannet_scene(scene, root, stride_written=SCANNET_STRIDE)
    for masks, noise in (("noisy", 1.0), ("perfect", 0.0)):
        segmenter = SimulatedSegmenter(noise=noise, errors=errors)  # seed 0, the run's default
        write_scene_masks(scene, folder, segmenter, SCANNET_STRIDE, MASK_FOLDERS[masks])
    done.write_text(json.dumps({"seconds": round(time.perf_counter() - t0, 1)}))
    print(f"wrote {folder} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return scene.name


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides)


def _run(
    spec: str,
    experiment: str,
    masks: str,
    scannet_root: Path,
    mesh: str,
    errors: str,
    extra: tuple[str, ...] = (),
) -> dict[str, float]:
    """Class-agnostic AP (%) of every score method on one scene (``extra``: more overrides)."""
    preset, seed = spec.split(":")
    overrides = [f"experiment={experiment}", *extra, "score.method=detection"]
    if preset == "scannet-format":
        name = write_scannet_format(scannet_root, int(seed), mesh, errors)
        from bench_pipeline import scannet_overrides  # a user's scene: every frame, its masks

        overrides += [
            *scannet_overrides(scannet_root / f"{mesh}_{errors}", name),
            f"segmenter.folder={MASK_FOLDERS[masks]}",
        ]
        cfg = _compose(overrides)
        scene = instantiate(cfg.dataset).load_scene(name)
    else:
        overrides += [f"dataset.preset={preset}", f"segmenter.errors={errors}"]
        if masks == "perfect":
            overrides.append("segmenter.noise=0")
        cfg = _compose(overrides)
        scene = make_synthetic_scene(preset, seed=int(seed), mesh=mesh)
    pipeline = instantiate(cfg.pipeline)
    imap = pipeline.run(scene, instantiate(cfg.segmenter))
    support = pipeline.score.last_support
    gt = scene.gt.instance_ids
    out = {}
    for method in COLUMNS:
        if method == "oracle":
            scores = oracle_scores(imap.point_instance, gt, imap.num_instances)
        else:
            scores = scores_of(support, method)
        out[method] = round(100 * scene_ap(imap.point_instance, gt, scores, scene.name)["ap"], 1)
    return out


def oracle_scores(point_instance, gt, num_instances: int):
    """(K,) each instance's IoU with the GT instance it overlaps best (0 for none): a ranking
    that knows the answer, the ceiling of the ``score.method`` methods on one map."""
    iou = compare_instances(point_instance, gt, num_instances=num_instances).iou  # (K, G)
    return iou.max(1).values if iou.shape[1] else torch.zeros(num_instances)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=[*SYNTHETIC, *SCANNET_FORMAT])
    parser.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS))
    parser.add_argument(
        "--scannet-root", type=Path, default=Path(tempfile.gettempdir()) / "ovmap_scores_scannet"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--mesh", default="reconstructed", choices=("reconstructed", "exact"))
    parser.add_argument("--errors", default="consistent", choices=("consistent", "iid"))
    parser.add_argument(
        "--stem", default=None, help="results file name (default scores_<mesh>_<errors>)"
    )
    parser.add_argument("--masks", nargs="+", default=["noisy", "perfect"])
    parser.add_argument(
        "--override", nargs="*", default=[], help="more Hydra overrides of every run"
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="keep the rows of other experiments from the existing scores.json",
    )
    args = parser.parse_args()
    register_configs()
    stem = args.stem or f"scores_{args.mesh}_{args.errors}"
    rows = []
    if args.reuse and (args.out / f"{stem}.json").is_file():
        old = json.loads((args.out / f"{stem}.json").read_text())
        rows = [r for r in old if r["experiment"] not in args.experiments]
    for spec in args.scenes:
        for experiment in args.experiments:
            for masks in args.masks:
                ap = _run(
                    spec,
                    experiment,
                    masks,
                    args.scannet_root,
                    args.mesh,
                    args.errors,
                    tuple(args.override),
                )
                rows.append(
                    {
                        "scene": spec,
                        "experiment": experiment,
                        "masks": masks,
                        "mesh": args.mesh,
                        "errors": args.errors,
                        "overrides": args.override,
                        "ap": ap,
                    }
                )
                print(spec, experiment, masks, ap, file=sys.stderr, flush=True)
    setting = f"`dataset.mesh={args.mesh}`, `segmenter.errors={args.errors}`"
    if args.override:
        setting += ", " + ", ".join(f"`{o}`" for o in args.override)
    _write(args.out, stem, rows, setting)


def _write(out: Path, stem: str, rows: list[dict], setting: str) -> None:
    write_results(
        out,
        stem,
        rows,
        _markdown(rows),
        "Class-agnostic AP (%) of `experiment=ovmap_paper`, `ovmap_plus` and "
        "`ovmap_plus_consensus` with each `score.method` and the GT-ranked oracle "
        f"(`experiments/scores.py`), {setting}; * = a scene the scores and ovmap_plus were "
        "chosen on (issue 16).",
    )


def _group(spec: str) -> str:
    if spec.startswith("scannet-format:"):
        return "ScanNet-format"
    return "synthetic, chosen on" if spec in CHOSEN_ON else "synthetic, held out"


def _summary(values: list[float]) -> str:
    """Mean ± population standard deviation [min–max] of per-scene APs."""
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return (
        f"{statistics.fmean(values):.1f} ± {statistics.pstdev(values):.1f} "
        f"[{min(values):.1f}–{max(values):.1f}]"
    )


def _markdown(rows: list[dict]) -> str:
    experiments = list(dict.fromkeys(r["experiment"] for r in rows))
    groups = list(dict.fromkeys(_group(r["scene"]) for r in rows))
    out = []
    # 1. the summary: each experiment by its own score, noisy vs perfect, per group of scenes.
    out.append(
        "Mean ± spread (population SD) [min–max] over the scenes of each group; each experiment "
        "ranked by its own score (ovmap_paper: uniform 1.0, ovmap_plus and ovmap_plus_consensus: support_retention); `share` = "
        "noisy as a share of perfect.\n"
    )
    head = (
        "| experiment (score) | scenes | noisy | perfect | share |\n| --- | --- | --- | --- | --- |"
    )
    lines = [head]
    for experiment in experiments:
        own = OWN_SCORE.get(experiment, "uniform")
        for group in groups:
            pick = {
                m: [
                    r["ap"][own]
                    for r in rows
                    if r["experiment"] == experiment
                    and r["masks"] == m
                    and _group(r["scene"]) == group
                ]
                for m in ("noisy", "perfect")
            }
            if not pick["noisy"] or not pick["perfect"]:
                continue
            share = 100 * statistics.fmean(pick["noisy"]) / statistics.fmean(pick["perfect"])
            lines.append(
                f"| {experiment} ({own}) | {group} ({len(pick['noisy'])}) | "
                f"{_summary(pick['noisy'])} | {_summary(pick['perfect'])} | {share:.0f} % |"
            )
    out.append("\n".join(lines) + "\n")
    # 2. every score method: means per experiment, masks and group of scenes.
    out.append(
        "\nMean AP of every score method (same runs; the maps differ only in their scores).\n"
    )
    head = "| experiment | masks | scenes | " + " | ".join(COLUMNS) + " |\n"
    head += "| --- " * (3 + len(COLUMNS)) + "|"
    lines = [head]
    for experiment in experiments:
        for masks in ("noisy", "perfect"):
            for group in groups:
                sel = [
                    r
                    for r in rows
                    if r["experiment"] == experiment
                    and r["masks"] == masks
                    and _group(r["scene"]) == group
                ]
                if sel:
                    cells = " | ".join(
                        f"{statistics.fmean(r['ap'][m] for r in sel):.1f}" for m in COLUMNS
                    )
                    lines.append(f"| {experiment} | {masks} | {group} ({len(sel)}) | {cells} |")
    out.append("\n".join(lines) + "\n")
    # 3. every scene.
    out.append("\nEvery scene.\n")
    head = "| scene | experiment | masks | " + " | ".join(COLUMNS) + " |\n"
    head += "| --- " * (3 + len(COLUMNS)) + "|"
    lines = [head]
    for r in rows:
        mark = "*" if r["scene"] in CHOSEN_ON else ""
        cells = " | ".join(str(r["ap"][m]) for m in COLUMNS)
        lines.append(f"| {r['scene']}{mark} | {r['experiment']} | {r['masks']} | {cells} |")
    out.append("\n".join(lines) + "\n")
    return "\n".join(out)


if __name__ == "__main__":
    main()
