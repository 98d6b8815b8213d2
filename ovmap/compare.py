"""A map against its ground truth, instance by instance: which prediction matches which GT
instance, which are false positives, missed, merged or split (the viewer's and the pictures'
error colouring).

The matching is the evaluator's at IoU 0.5 (``eval.protocol``): class-agnostic (GT of classes
outside the base benchmark, e.g. ScanNet200's wall and floor, is void), predictions and GT instances with fewer than ``min_region_size`` points left out, a pair matches when its IoU is
strictly above 0.5, GT instances taken in ascending id order and each given the free prediction
of highest IoU above the threshold (the evaluator takes the first in file order; for a map's
disjoint instances at most one prediction can pass 0.5, so the two agree). An unmatched
prediction is a false positive unless more than half of it lies on unannotated points or on GT
instances too small to count, which the evaluator ignores; those are ``ignored`` here.

Beyond the evaluator, two labels name *why* an instance fails:

- **merged**: one prediction holds at least ``part`` (default half) of each of two or more GT
  instances (a chair and its table as one instance);
- **split**: one GT instance has at least ``part_split`` (default a fifth) of its points in each
  of two or more predictions, none of which matches it alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from eval import EvalScene, evaluate, get_benchmark
from eval.protocol import INSTANCE_ID_BASE, MIN_REGION_SIZE
from ovmap.errors import InputError
from ovmap.utils.colour import hsv_to_rgb

MATCH_IOU = 0.5
"""A prediction matches a GT instance when their IoU is strictly above this (AP50's rule)."""


@dataclass
class Comparison:
    """Predictions (P = the map's K instances) against GT instances (G) of one scene.

    Attributes:
        gt_ids: (G,) int64 GT ids (``label * 1000 + instance``), ascending; only instances with
            at least ``min_region_size`` points.
        gt_sizes: (G,) int64 points of each GT instance.
        pred_sizes: (P,) int64 points of each prediction.
        intersections: (P, G) int64 shared points.
        pred_match: (P,) int64 index into ``gt_ids`` of each prediction's match, -1 = none.
        gt_match: (G,) int64 prediction matched to each GT instance, -1 = missed.
        false_positive: (P,) bool unmatched predictions the evaluator counts against the map.
        ignored: (P,) bool unmatched predictions the evaluator ignores (mostly unannotated, or
            smaller than ``min_region_size``).
        merged: prediction → the GT indices (≥ 2) it holds at least ``part`` of each.
        split: GT index → the predictions (≥ 2) holding at least ``part_split`` of it, for GT
            instances no prediction matches.
    """

    gt_ids: Tensor
    gt_sizes: Tensor
    pred_sizes: Tensor
    intersections: Tensor
    pred_match: Tensor
    gt_match: Tensor
    false_positive: Tensor
    ignored: Tensor
    merged: dict[int, list[int]] = field(default_factory=dict)
    split: dict[int, list[int]] = field(default_factory=dict)

    @property
    def iou(self) -> Tensor:
        """(P, G) float32 IoU of every prediction with every GT instance."""
        inter = self.intersections.to(torch.float32)
        union = self.pred_sizes[:, None] + self.gt_sizes[None, :] - self.intersections
        return inter / union.clamp_min(1).to(torch.float32)

    def matched_iou(self) -> Tensor:
        """(P,) float32 IoU of each prediction with its matched GT instance; with no match,
        its best IoU with any GT instance (0 when it overlaps none)."""
        iou = self.iou
        if iou.shape[1] == 0:
            return torch.zeros(iou.shape[0])
        best = iou.max(1).values
        has = self.pred_match >= 0
        rows = has.nonzero().squeeze(1)
        best[rows] = iou[rows, self.pred_match[rows]]
        return best

    @property
    def num_matched(self) -> int:
        """Matched (prediction, GT) pairs."""
        return int((self.gt_match >= 0).sum())

    @property
    def missed(self) -> Tensor:
        """(G,) bool GT instances no prediction matches."""
        return self.gt_match < 0

    def summary(self) -> str:
        """One line: matched, false positives, missed, merged and split counts.

        Example:
            >>> gt = torch.tensor([2001] * 200 + [2002] * 200)
            >>> c = compare_instances(torch.tensor([0] * 400), gt)
            >>> c.summary()
            'matched 0 · false positives 1 · missed 2 · merged 1 · split 0'
        """
        return (
            f"matched {self.num_matched} · false positives {int(self.false_positive.sum())} · "
            f"missed {int(self.missed.sum())} · merged {len(self.merged)} · split {len(self.split)}"
        )

    def legend(self, limit: int = 4) -> list[str]:
        """Lines naming the merged and split instances (at most ``limit`` of each, then a count).

        Example:
            >>> gt = torch.tensor([2001] * 200 + [2002] * 200)
            >>> compare_instances(torch.tensor([0] * 400), gt).legend()
            ['merged: prediction 0 holds GT 2001, 2002']
        """
        lines = []
        for p, gs in list(self.merged.items())[:limit]:
            names = ", ".join(str(int(self.gt_ids[g])) for g in gs)
            lines.append(f"merged: prediction {p} holds GT {names}")
        if len(self.merged) > limit:
            lines.append(f"merged: {len(self.merged) - limit} more")
        for g, ps in list(self.split.items())[:limit]:
            names = ", ".join(str(p) for p in ps)
            lines.append(f"split: GT {int(self.gt_ids[g])} over predictions {names}")
        if len(self.split) > limit:
            lines.append(f"split: {len(self.split) - limit} more")
        return lines


def compare_instances(
    point_instance: Tensor,
    gt_instance: Tensor,
    *,
    num_instances: int | None = None,
    base: str = "scannet200",
    min_region_size: int = MIN_REGION_SIZE,
    part: float = 0.5,
    part_split: float = 0.2,
) -> Comparison:
    """Matches a map's instances to the GT instances of the same points (class-agnostic).

    Args:
        point_instance: (N,) int64 predicted instance per point, -1 = none.
        gt_instance: (N,) int64 GT ids ``label * 1000 + instance`` per point, 0 = unannotated.
        num_instances: K predictions (default: ``point_instance.max() + 1``).
        base: the benchmark whose classes count as GT, as the class-agnostic evaluator's
            ``eval.base``: ``scannet200`` (wall and floor are void) or ``replica``.
        min_region_size: GT instances and predictions with fewer points are left out of the
            matching, as the evaluator does (100 points).
        part: share of a GT instance a prediction must hold to count as merging it.
        part_split: share of a GT instance each of two predictions must hold to split it.

    Returns:
        The ``Comparison``.

    Raises:
        InputError: shapes differ or ids are out of range.

    Example:
        >>> gt = torch.tensor([2001] * 150 + [4001] * 150 + [0] * 100)
        >>> pred = torch.tensor([0] * 150 + [1] * 140 + [2] * 110)
        >>> c = compare_instances(pred, gt)
        >>> c.pred_match.tolist(), c.false_positive.tolist(), c.ignored.tolist()
        ([0, 1, -1], [False, False, False], [False, False, True])
    """
    pred = torch.as_tensor(point_instance).cpu().to(torch.int64)
    gt = torch.as_tensor(gt_instance).cpu().to(torch.int64)
    if pred.ndim != 1 or pred.shape != gt.shape:
        raise InputError(
            f"point_instance {tuple(pred.shape)} and gt_instance {tuple(gt.shape)} must be the "
            "same (N,)"
        )
    if pred.numel() and int(pred.min()) < -1:
        raise InputError("point_instance must be >= -1 (-1 = no instance)")
    if gt.numel() and int(gt.min()) < 0:
        raise InputError("gt_instance must be >= 0 (0 = unannotated)")
    k = int(pred.max()) + 1 if num_instances is None and pred.numel() else (num_instances or 0)
    counted = torch.tensor(get_benchmark("class_agnostic", base).gt_class_ids, dtype=torch.int64)
    annotated = (gt >= INSTANCE_ID_BASE) & torch.isin(gt // INSTANCE_ID_BASE, counted)
    ids, inverse, sizes = torch.unique(gt[annotated], return_inverse=True, return_counts=True)
    code = torch.full_like(gt, -1)
    code[annotated] = inverse
    keep = sizes >= min_region_size  # (G_all,)
    g_all = ids.numel()
    has = pred >= 0
    joint = torch.bincount(
        pred[has] * (g_all + 1) + (code[has] + 1), minlength=k * (g_all + 1)
    ).reshape(k, g_all + 1)  # column 0: points off every GT instance
    pred_sizes = joint.sum(1)
    inter_all = joint[:, 1:]  # (K, G_all)
    small_gt = inter_all[:, ~keep].sum(1)
    inter = inter_all[:, keep]
    gt_ids, gt_sizes = ids[keep], sizes[keep]
    union = pred_sizes[:, None] + gt_sizes[None, :] - inter
    iou = inter.to(torch.float64) / union.clamp_min(1).to(torch.float64)
    eligible = pred_sizes >= min_region_size
    candidate = (iou > MATCH_IOU) & eligible[:, None]
    g = gt_ids.numel()
    pred_match = torch.full((k,), -1, dtype=torch.int64)
    gt_match = torch.full((g,), -1, dtype=torch.int64)
    for j in range(g):  # GT in ascending id order, as the evaluator walks them
        free = candidate[:, j] & (pred_match < 0)
        if bool(free.any()):
            p = int(torch.where(free, iou[:, j], torch.full_like(iou[:, j], -1.0)).argmax())
            pred_match[p], gt_match[j] = j, p
    unmatched = pred_match < 0
    ignore_ratio = (joint[:, 0] + small_gt).to(torch.float64) / pred_sizes.clamp_min(1)
    ignored = unmatched & ((ignore_ratio > MATCH_IOU) | ~eligible)
    false_positive = unmatched & ~ignored
    share = inter.to(torch.float64) / gt_sizes.clamp_min(1)[None, :].to(torch.float64)  # (K, G)
    merged = {}
    for p in range(k):
        held = (share[p] >= part).nonzero().squeeze(1).tolist()
        if len(held) >= 2:
            merged[p] = held
    split = {}
    for j in (gt_match < 0).nonzero().squeeze(1).tolist():
        parts = (share[:, j] >= part_split).nonzero().squeeze(1).tolist()
        if len(parts) >= 2:
            split[j] = parts
    return Comparison(
        gt_ids=gt_ids,
        gt_sizes=gt_sizes,
        pred_sizes=pred_sizes,
        intersections=inter,
        pred_match=pred_match,
        gt_match=gt_match,
        false_positive=false_positive,
        ignored=ignored,
        merged=merged,
        split=split,
    )


def agnostic_base(config: dict) -> str:
    """The class-agnostic base benchmark of a run's config (``eval.base``, or the semantic
    benchmark it evaluates), for ``compare_instances``.

    Example:
        >>> agnostic_base({"eval": {"benchmark": "replica"}}), agnostic_base({})
        ('replica', 'scannet200')
    """
    node = (config or {}).get("eval") or {}
    bench = node.get("benchmark", "class_agnostic")
    return node.get("base", "scannet200") if bench == "class_agnostic" else bench


FALSE_POSITIVE_COLOR = (228, 26, 28)
"""Red: a prediction that matches no GT instance (and that the evaluator counts)."""
MISSED_COLOR = (152, 78, 163)
"""Purple: a GT instance no prediction matches."""
IGNORED_COLOR = (160, 190, 215)
"""Pale blue: an unmatched prediction the evaluator ignores (mostly on unannotated points)."""
NONE_COLOR = (200, 200, 200)
"""Grey: no instance (prediction side) or unannotated (GT side)."""


def pair_palette(n: int, seed: int = 11) -> Tensor:
    """(n, 3) uint8 distinct colours for matched pairs, avoiding the red, purple and grey that
    mark errors (golden-ratio hues in a band away from them, varied value).

    Example:
        >>> pair_palette(3).shape
        torch.Size([3, 3])
    """
    i = torch.arange(n, dtype=torch.float64)
    hue = (0.08 + ((i * 0.618033988749895 + seed * 0.1) % 1.0) * 0.62) % 1.0  # 29°..252°
    sat = 0.55 + 0.35 * ((i * 0.37) % 1.0)
    val = 0.70 + 0.25 * ((i * 0.53) % 1.0)
    rgb = hsv_to_rgb(hue.float(), sat.float(), val.float())
    return (rgb * 255).round().clamp(0, 255).to(torch.uint8)


def error_colors(
    comparison: Comparison, point_instance: Tensor, gt_instance: Tensor
) -> tuple[Tensor, Tensor]:
    """Per-point colours of both sides: each matched pair in one colour on the prediction and
    the ground truth, false positives red, missed GT instances purple, ignored predictions pale
    blue, no instance / unannotated grey.

    Returns:
        ``(pred_colors (N, 3), gt_colors (N, 3))`` uint8.
    """
    pred = torch.as_tensor(point_instance).cpu().to(torch.int64)
    gt = torch.as_tensor(gt_instance).cpu().to(torch.int64)
    k, g = comparison.pred_match.numel(), comparison.gt_ids.numel()
    palette = pair_palette(max(g, 1))
    pred_table = torch.tensor(NONE_COLOR, dtype=torch.uint8).repeat(k + 1, 1)  # row k: none
    matched = comparison.pred_match >= 0
    pred_table[:k][matched] = palette[comparison.pred_match[matched]]
    pred_table[:k][comparison.false_positive] = torch.tensor(
        FALSE_POSITIVE_COLOR, dtype=torch.uint8
    )
    pred_table[:k][comparison.ignored] = torch.tensor(IGNORED_COLOR, dtype=torch.uint8)
    pred_colors = pred_table[torch.where(pred >= 0, pred, torch.full_like(pred, k))]
    gt_table = torch.tensor(NONE_COLOR, dtype=torch.uint8).repeat(g + 1, 1)  # row g: none
    gt_table[:g] = palette[:g]
    gt_table[:g][comparison.missed] = torch.tensor(MISSED_COLOR, dtype=torch.uint8)
    index = torch.from_numpy(gt_instance_index(gt, comparison))
    gt_colors = gt_table[torch.where(index >= 0, index, torch.full_like(index, g))]
    return pred_colors, gt_colors


def gt_instance_index(gt_instance: Tensor, comparison: Comparison) -> np.ndarray:
    """(N,) int64 index into ``comparison.gt_ids`` of each point's GT instance, -1 = none."""
    gt = torch.as_tensor(gt_instance).cpu().to(torch.int64)
    g = comparison.gt_ids.numel()
    if g == 0:
        return np.full(gt.shape[0], -1, dtype=np.int64)
    pos = torch.searchsorted(comparison.gt_ids, gt).clamp_max(g - 1)
    return torch.where(comparison.gt_ids[pos] == gt, pos, torch.full_like(pos, -1)).numpy()


def scene_ap(
    point_instance: Tensor,
    gt_instance: Tensor,
    scores: Tensor | None = None,
    name: str = "scene",
    base: str = "scannet200",
) -> dict[str, float]:
    """Class-agnostic AP / AP50 / AP25 (fractions) of one scene's map, by the evaluator.

    Args:
        point_instance: (N,) int64 predicted instance per point, -1 = none.
        gt_instance: (N,) int64 GT ids per point, 0 = unannotated.
        scores: (K,) instance confidences; None = 1.0 each (the paper's uniform scores).
        name: the scene's name (error messages).
        base: the benchmark whose classes count as GT (``compare_instances``).

    Example:
        >>> gt = torch.tensor([2001] * 150 + [4001] * 150)
        >>> scene_ap(torch.tensor([0] * 150 + [1] * 150), gt)["ap"]
        1.0
    """
    pred = torch.as_tensor(point_instance).cpu().to(torch.int64)
    if scores is None:
        scores = torch.ones(int(pred.max()) + 1 if pred.numel() and int(pred.max()) >= 0 else 0)
    k = scores.numel()
    scene = EvalScene.from_instance_ids(
        name,
        torch.as_tensor(gt_instance).cpu().numpy(),
        pred.numpy(),
        labels=np.zeros(k, dtype=np.int64),
        scores=scores.cpu().numpy(),
    )
    summary = evaluate([scene], get_benchmark("class_agnostic", base)).summary()
    return {key: float(summary[key]) for key in ("ap", "ap50", "ap25")}


def ap_line(ap: dict[str, float]) -> str:
    """The title line of a scene's ``scene_ap`` (the pictures' and the viewer's).

    Example:
        >>> ap_line({"ap": 0.5, "ap50": 0.75, "ap25": 1.0})
        'class-agnostic AP 50.0 · AP50 75.0 · AP25 100.0'
    """
    return (
        f"class-agnostic AP {100 * ap['ap']:.1f} · AP50 {100 * ap['ap50']:.1f} · "
        f"AP25 {100 * ap['ap25']:.1f}"
    )
