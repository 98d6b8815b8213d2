"""Where the paper's pipeline loses instances (issue 16): for every GT instance of a scene, the
stage that lost it, with noisy and with perfect 2D masks.

Each GT instance (ScanNet200's class-agnostic protocol: wall and floor are void, 100 points at
least) is followed through the pipeline's records (``OVMapPipeline.trace``):

- **merge**: no merged 3D group (before voting; groups may overlap) has IoU > 0.5 with it, so no
  later stage can recover it; split in the merge when ≥ 2 groups each hold a fifth of it, merged
  when the best-covering group holds half of another GT instance too;
- **voting**: some group matched it, but after superpoint voting no voted instance does;
- **post-process**: the voted map matched it, the final map (DBSCAN split, small instances
  removed) does not;
- **matched**: the final map matches it (``ovmap.compare``: the evaluator's rule at IoU 0.5;
  superpoint voting can make a match out of groups none of which matched alone).

Lost instances are further called merged (one final prediction holds half of it and of another)
or split (an unmatched GT with a fifth of it in each of two or more predictions), as the viewer's
legend does. Prints a table per preset and writes ``experiments/results/breakdown.{md,json}``.

With ``--corruptions`` it also measures which of the simulated segmenter's corruptions
(``ovmap.synthetic.SimulatedSegmenter``; ``--errors iid``: under- and over-segmentation,
boundary noise, spurious masks, missed small objects; ``--errors consistent``, the default:
held merges and splits, their view flips, misses, boundary noise, spurious masks, score noise)
costs the most: the class-agnostic AP (ranked by the experiment's
own score) with all of them, with each one switched off in turn, and with none (perfect masks).

    .venv/bin/python experiments/breakdown.py --experiment ovmap_plus --corruptions \
        --scenes default:0 default:1 default:2 tiny:0 tiny:1 --stem breakdown_consistent
    .venv/bin/python experiments/breakdown.py --experiment ovmap_plus --corruptions \
        --scenes default:0 default:1 default:2 tiny:0 tiny:1 --mesh exact --errors iid  # issue 16
    .venv/bin/python experiments/breakdown.py --experiment ovmap_plus_consensus --corruptions \
        --scenes default:0 default:1 default:2 tiny:0 tiny:1 --stem breakdown_ovmap_plus_consensus
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from ovmap.compare import MATCH_IOU, compare_instances, gt_instance_index, scene_ap  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.utils.io import write_results  # noqa: E402

STAGES = ("matched", "merge", "voting", "post-process")
CORRUPTIONS = {
    "iid": {
        "under-segmentation": ["segmenter.under_prob=0"],
        "over-segmentation": ["segmenter.over_prob=0"],
        "boundary noise": ["segmenter.boundary_prob=0"],
        "spurious masks": ["segmenter.spurious_rate=0"],
        "missed small objects": ["segmenter.miss_small_prob=0"],
    },
    "consistent": {
        "held merges": ["segmenter.merge_neighbour_prob=0", "segmenter.merge_support_prob=0"],
        "held splits": ["segmenter.split_prob=0"],
        "view flips": [
            "segmenter.flip_base=0",
            "segmenter.flip_angle=0",
            "segmenter.flip_distance=0",
            "segmenter.flip_occlusion=0",
        ],
        "misses": ["segmenter.miss_max=0"],
        "boundary noise": ["segmenter.boundary_prob=0"],
        "spurious masks": ["segmenter.spurious_rate=0"],
        "score noise": ["segmenter.score_sigma=0"],
    },
}
"""Each error model's corruptions (``segmenter.errors``) and the overrides that switch one off."""


def group_gt_iou(merged, gt_index: torch.Tensor, num_gt: int, gt_sizes: torch.Tensor):
    """(G, num_gt) IoU of every merged group (overlapping point sets) with every GT instance,
    and (G, num_gt) intersections."""
    g = merged.num_groups
    pts, grp = merged.point_idx.cpu(), merged.group_idx.cpu()
    code = gt_index[pts]
    keep = code >= 0
    inter = torch.bincount(grp[keep] * num_gt + code[keep], minlength=g * num_gt).reshape(g, num_gt)
    size = torch.bincount(grp, minlength=g)
    union = size[:, None] + gt_sizes[None, :] - inter
    return inter.double() / union.clamp_min(1).double(), inter


def breakdown(pipeline, scene, segmenter) -> list[dict]:
    """One row per counted GT instance: its fate and why."""
    imap = pipeline.run(scene, segmenter)
    trace = pipeline.trace
    gt = scene.gt.instance_ids
    final = compare_instances(imap.point_instance, gt, num_instances=imap.num_instances)
    voted_ids = trace.voted.point_group.cpu()
    voted = compare_instances(voted_ids, gt, num_instances=trace.merged.num_groups)
    index = torch.from_numpy(gt_instance_index(gt, final))
    g_n = final.gt_ids.numel()
    iou, inter = group_gt_iou(trace.merged, index, g_n, final.gt_sizes)
    share = inter.double() / final.gt_sizes.clamp_min(1)[None, :].double()
    rows = []
    for j in range(g_n):
        if int(final.gt_match[j]) >= 0:
            stage = "matched"
        elif not bool((iou[:, j] > MATCH_IOU).any()):
            stage = "merge"
        elif int(voted.gt_match[j]) < 0:
            stage = "voting"
        else:
            stage = "post-process"
        how = ""
        if stage == "merge":
            best = int(share[:, j].argmax())
            if int((share[:, j] >= 0.2).sum()) >= 2:
                how = "split"
            elif bool(((share[best] >= 0.5) & (torch.arange(g_n) != j)).any()):
                how = "merged"
            else:
                how = "partial"
        elif stage != "matched":
            merged_into = [p for p, gs in final.merged.items() if j in gs]
            how = "merged" if merged_into else ("split" if j in final.split else "partial")
        rows.append(
            {
                "gt": int(final.gt_ids[j]),
                "points": int(final.gt_sizes[j]),
                "stage": stage,
                "how": how,
                "best_group_iou": round(float(iou[:, j].max()) if iou.numel() else 0.0, 3),
            }
        )
    return rows


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides)


def corruption_ap(
    experiment: str, spec: str, mesh: str, errors: str, extra: tuple[str, ...] = ()
) -> dict[str, float]:
    """Class-agnostic AP (%) of one scene with every corruption, each one off, and none."""
    preset, seed = spec.split(":")
    scene = make_synthetic_scene(preset, seed=int(seed), mesh=mesh)
    base = [f"experiment={experiment}", f"dataset.preset={preset}", f"segmenter.errors={errors}"]
    base += list(extra)
    runs = {"all": [], **{f"no {k}": v for k, v in CORRUPTIONS[errors].items()}}
    runs["none (perfect masks)"] = ["segmenter.noise=0"]
    out = {}
    for name, extra in runs.items():
        cfg = _compose([*base, *extra])
        imap = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
        scores = imap.scores if not cfg.eval.uniform_scores else None
        ap = scene_ap(imap.point_instance, scene.gt.instance_ids, scores, scene.name)["ap"]
        out[name] = round(100 * ap, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["default:0", "default:1", "default:2"])
    parser.add_argument("--experiment", default="ovmap_paper")
    parser.add_argument("--corruptions", action="store_true", help="also the corruptions' cost")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--stem", default="breakdown", help="results file name, without suffix")
    parser.add_argument("--mesh", default="reconstructed", choices=("reconstructed", "exact"))
    parser.add_argument("--errors", default="consistent", choices=("consistent", "iid"))
    parser.add_argument(
        "--override", nargs="*", default=[], help="more Hydra overrides of every run"
    )
    args = parser.parse_args()
    register_configs()
    results = []
    for spec in args.scenes:
        preset, seed = spec.split(":")
        scene = make_synthetic_scene(preset, seed=int(seed), mesh=args.mesh)
        for masks in ("noisy", "perfect"):
            overrides = [
                f"experiment={args.experiment}",
                f"dataset.preset={preset}",
                f"segmenter.errors={args.errors}",
                *args.override,
            ]
            if masks == "perfect":
                overrides.append("segmenter.noise=0")
            cfg = _compose(overrides)
            rows = breakdown(instantiate(cfg.pipeline), scene, instantiate(cfg.segmenter))
            results.append({"scene": spec, "masks": masks, "instances": rows})
            counts = Counter((r["stage"], r["how"]) for r in rows)
            print(spec, masks, dict(counts), file=sys.stderr, flush=True)
    corruptions = {}
    if args.corruptions:
        for spec in args.scenes:
            corruptions[spec] = corruption_ap(
                args.experiment, spec, args.mesh, args.errors, tuple(args.override)
            )
            print(spec, corruptions[spec], file=sys.stderr, flush=True)
    text = _markdown(results)
    if corruptions:
        text += "\n" + _corruption_markdown(corruptions, args.experiment)
    write_results(
        args.out,
        args.stem,
        {
            "experiment": args.experiment,
            "mesh": args.mesh,
            "errors": args.errors,
            "overrides": args.override,
            "scenes": results,
            "corruptions": corruptions,
        },
        text,
        f"Where `experiment={args.experiment}` loses GT instances (`experiments/breakdown.py`), "
        f"`dataset.mesh={args.mesh}`, `segmenter.errors={args.errors}`: the stage after which no "
        "prediction matches a GT instance at IoU 0.5, and how.",
    )


def _corruption_markdown(corruptions: dict[str, dict[str, float]], experiment: str) -> str:
    """The corruptions' table: AP per scene and the mean, with the mean's gain over 'all'."""
    names = list(next(iter(corruptions.values())))
    head = (
        f"Class-agnostic AP (%) of `experiment={experiment}` with the simulated segmenter's "
        "corruptions, each switched off in turn (`--corruptions`); the last row is the mean's "
        "gain over all corruptions on.\n\n"
    )
    head += "| scene | " + " | ".join(names) + " |\n" + "| --- " * (1 + len(names)) + "|\n"
    lines = [
        f"| {s} | " + " | ".join(str(r[n]) for n in names) + " |" for s, r in corruptions.items()
    ]
    mean = {n: sum(r[n] for r in corruptions.values()) / len(corruptions) for n in names}
    lines.append("| mean | " + " | ".join(f"{mean[n]:.1f}" for n in names) + " |")
    lines.append("| gain | " + " | ".join(f"{mean[n] - mean['all']:+.1f}" for n in names) + " |")
    return head + "\n".join(lines) + "\n"


def _markdown(results: list[dict]) -> str:
    kinds = [
        ("matched", ""),
        ("merge", "split"),
        ("merge", "merged"),
        ("merge", "partial"),
        ("voting", "merged"),
        ("voting", "split"),
        ("voting", "partial"),
        ("post-process", "merged"),
        ("post-process", "split"),
        ("post-process", "partial"),
    ]
    head = "| scene | masks | GT | " + " | ".join(f"{s} {h}".strip() for s, h in kinds) + " |\n"
    head += "| --- " * (3 + len(kinds)) + "|\n"
    lines = []
    totals: dict[str, Counter] = {"noisy": Counter(), "perfect": Counter()}
    for r in results:
        c = Counter((i["stage"], i["how"]) for i in r["instances"])
        totals[r["masks"]].update(c)
        totals[r["masks"]]["gt"] += len(r["instances"])
        cells = " | ".join(str(c[k]) for k in kinds)
        lines.append(f"| {r['scene']} | {r['masks']} | {len(r['instances'])} | {cells} |")
    for masks, c in totals.items():
        if c["gt"]:
            cells = " | ".join(str(c[k]) for k in kinds)
            lines.append(f"| all | {masks} | {c['gt']} | {cells} |")
    return head + "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
