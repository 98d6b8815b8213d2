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

    .venv/bin/python experiments/breakdown.py --scenes default:0 default:1 default:2 tiny:0 tiny:1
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

from ovmap.compare import MATCH_IOU, compare_instances, gt_instance_index  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.utils.io import write_results  # noqa: E402

STAGES = ("matched", "merge", "voting", "post-process")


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["default:0", "default:1", "default:2"])
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = parser.parse_args()
    register_configs()
    results = []
    for spec in args.scenes:
        preset, seed = spec.split(":")
        scene = make_synthetic_scene(preset, seed=int(seed))
        for masks in ("noisy", "perfect"):
            overrides = ["experiment=ovmap_paper", f"dataset.preset={preset}"]
            if masks == "perfect":
                overrides.append("segmenter.noise=0")
            with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
                cfg = compose("config", overrides)
            rows = breakdown(instantiate(cfg.pipeline), scene, instantiate(cfg.segmenter))
            results.append({"scene": spec, "masks": masks, "instances": rows})
            counts = Counter((r["stage"], r["how"]) for r in rows)
            print(spec, masks, dict(counts), file=sys.stderr, flush=True)
    write_results(
        args.out,
        "breakdown",
        results,
        _markdown(results),
        "Where `experiment=ovmap_paper` loses GT instances (`experiments/breakdown.py`): the "
        "stage after which no prediction matches a GT instance at IoU 0.5, and how.",
    )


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
