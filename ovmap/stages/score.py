"""The score stage: each instance's confidence, which the ScanNet protocol ranks predictions by.

The paper scores every instance 1.0 (``uniform``; its AP says nothing about which instances the
method trusts). ``eq5`` is the score of the instance's best view (α·pixels + β·points, paper eq.
5), which favours big instances right or wrong. The others measure how consistently the views
support an instance, as the best 2D-only peers rank theirs (Open3DIS, MaskClustering,
OpenTrack3D rank by multi-view consistency):

- ``detection``: of the frames that see the instance, the fraction in which one of the 2D masks
  merged into it was detected (MaskClustering's view consensus, here with the merge's own
  membership). A frame sees it when at least ``seen_fraction`` of the points visible in its
  best-seen frame are visible there (the lift's depth test, at least ``min_seen_points``).
- ``confidence``: the mean 2D confidence (``Masks2D.scores``: CropFormer's / SAM's) of its masks.
- ``agreement``: the mean, over its points, of the share of its superpoint's votes its group
  won in dominant voting (1 = every lifted mask on that superpoint agreed).
- ``views``: the number of 2D masks merged into it (one per frame that detected it: Open3DIS and
  OpenMask3D-style view counts).
- ``support``: √views · agreement: how many views detected it, discounted by how much the votes
  on its points disagree. Chosen among products of the above on the synthetic presets `default`
  seeds 0–2 and `tiny` 0–1, and checked on held-out scenes (`experiments/scores.py`); the
  detection fraction, the 2D confidence and their products ranked worse there (a one-view
  fragment seen once has fraction 1).
- ``retention``: the share of its merged group's points the instance still holds after voting
  and post-processing (at most 1). A group that lost the vote on most of its superpoints to
  another group (a duplicate of an object merged apart), or a piece the post-process split off,
  keeps little of its group, however many views detected the group.
- ``support_retention``: √views · agreement · √retention (ovmap_plus): ``support`` discounted
  for instances that are what is left of a group. Chosen, like ``support``, on the chosen-on
  scenes and checked on the held-out and ScanNet-format ones (`experiments/scores.py`).

Semantic evaluation ranks by ``eval.semantic_score``: this score (``instance``), the instance's
class similarity, or the two multiplied (``ovmap.semantic.semantic_scores``; ovmap_plus).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame
from ovmap.errors import InputError
from ovmap.ops.groups import BestView
from ovmap.ops.lift import depth_visible
from ovmap.ops.scatter import scatter_sum
from ovmap.utils.params import Int, Metres, Share, check, checked, choices

ScoreMethod = Literal[
    "uniform",
    "eq5",
    "detection",
    "confidence",
    "agreement",
    "views",
    "support",
    "retention",
    "support_retention",
]
SCORE_METHODS = choices(ScoreMethod)
"""The ``score.method`` options (``ScoreStage.method``)."""

_NEEDS_FRAMES = ("detection",)


class SeenFrames:
    """Which scene points each frame sees (the lift's test, ``ovmap.ops.lift.depth_visible``),
    packed one bit a point, so that an instance's seen frames can be counted once the instances
    exist.

    Args:
        num_points: N.
        depth_tolerance: metres between a point's depth and its pixel's depth.
    """

    def __init__(self, num_points: int, depth_tolerance: float):
        self.num_points = num_points
        self.depth_tolerance = depth_tolerance
        self.frames: list[np.ndarray] = []  # packed (ceil(N / 8),) uint8 per frame

    def observe(self, points: Tensor, frames: list[Frame], depth: Tensor) -> None:
        """Records the points each of a batch's frames sees in ``depth`` (B, H, W)."""
        K = torch.stack([f.K for f in frames])
        c2w = torch.stack([f.cam_to_world for f in frames])
        seen, _ = depth_visible(points, K, c2w, depth, self.depth_tolerance)  # (B, N)
        for row in seen.cpu().numpy():
            self.frames.append(np.packbits(row))

    def counts(self, point_instance: Tensor, num_instances: int) -> Tensor:
        """(T, K) int64 points of each instance each frame saw."""
        pi = point_instance.cpu().numpy()
        has = pi >= 0
        out = np.zeros((len(self.frames), num_instances), dtype=np.int64)
        for t, packed in enumerate(self.frames):
            seen = np.unpackbits(packed, count=self.num_points).astype(bool) & has
            out[t] = np.bincount(pi[seen], minlength=num_instances)
        return torch.from_numpy(out)


@dataclass
class InstanceSupport:
    """Each instance's evidence across views (K instances), from which the scores are made.

    Attributes:
        eq5: (K,) float32 the best view's eq. 5 score.
        masks: (K,) int64 2D masks merged into its group (-1 unknown).
        seen: (K,) int64 frames that see it (-1 unknown: no frames observed).
        confidence: (K,) float32 mean 2D confidence of its masks (NaN unknown).
        agreement: (K,) float32 mean vote share of its points' superpoints (NaN unknown).
        retention: (K,) float32 share of its merged group's points it holds, in [0, 1] (NaN
            unknown; None = unknown for every instance).
    """

    eq5: Tensor
    masks: Tensor
    seen: Tensor
    confidence: Tensor
    agreement: Tensor
    retention: Tensor | None = None

    @property
    def detection(self) -> Tensor:
        """(K,) float32 masks / seen frames, in [0, 1] (NaN unknown)."""
        ok = (self.masks >= 0) & (self.seen > 0)
        frac = self.masks.to(torch.float32) / self.seen.clamp_min(1).to(torch.float32)
        return torch.where(ok, frac.clamp(0, 1), torch.full_like(frac, math.nan))


DEFAULT_DEPTH_TOLERANCE = 0.03
"""Metres: the visibility test's depth tolerance when neither the score stage nor a lift sets one."""


class ScoreStage:
    """Instance confidences (``score.method``; see the module doc for each method).

    Args:
        method: one of ``SCORE_METHODS``; ``eq5`` keeps the maps as before this stage existed.
        seen_fraction: ``detection``: a frame sees an instance when this share of the points
            visible in its best-seen frame are visible in it.
        min_seen_points: ... and at least this many.
        depth_tolerance: metres, the visibility test's; None = the lift's (``OVMapPipeline`` sets
            it to ``lift.depth_tolerance``; 3 cm, the projection lift's default, elsewhere).

    Raises:
        InputError: an unknown method (the message lists the valid ones) or bad parameters.
    """

    @checked("score")
    def __init__(
        self,
        method: ScoreMethod = "eq5",
        seen_fraction: Share = 0.2,
        min_seen_points: Int = 20,
        depth_tolerance: Metres | None = None,
    ):
        self.follows_lift = depth_tolerance is None
        if depth_tolerance is None:
            depth_tolerance = DEFAULT_DEPTH_TOLERANCE
        self.method = method
        self.last_support: InstanceSupport | None = None  # the last call's evidence (experiments)
        self.seen_fraction = float(seen_fraction)
        self.min_seen_points = min_seen_points
        self.depth_tolerance = float(depth_tolerance)

    @property
    def needs_frames(self) -> bool:
        """Whether the stage must see every frame's visibility (``start`` / ``observe``)."""
        return self.method in _NEEDS_FRAMES

    def start(self, num_points: int) -> SeenFrames | None:
        """The visibility record to fill during the frame pass, or None when not needed."""
        return SeenFrames(num_points, self.depth_tolerance) if self.needs_frames else None

    def support(
        self,
        point_instance: Tensor,
        best: BestView,
        superpoint: Tensor | None = None,
        vote_support: Tensor | None = None,
        seen: SeenFrames | None = None,
        group_points: Tensor | None = None,
    ) -> InstanceSupport:
        """Each instance's ``InstanceSupport``.

        Args:
            point_instance: (N,) int64 instance per point, -1 none (K instances = ``best``'s).
            best: (K,) records of the groups the instances come from (``MergedGroups.best``
                taken by the post-process's ``source``), with their support when known.
            superpoint: (N,) int64 superpoint of each point, for ``agreement``.
            vote_support: (S,) float32 share of each superpoint's votes its group won.
            seen: the frames' visibility (``start`` / ``SeenFrames.observe``).
            group_points: (K,) int64 points of the merged group each instance comes from (before
                voting), for ``retention``.
        """
        k = best.num_groups
        nan = torch.full((k,), math.nan)
        pi = point_instance.cpu()
        masks = best.masks.cpu().long() if best.has_support else torch.full((k,), -1)
        conf = (
            best.confidence.cpu() / best.masks.cpu().clamp_min(1).to(torch.float32)
            if best.has_support
            else nan.clone()
        )
        has = pi >= 0
        size = torch.bincount(pi[has], minlength=k).to(torch.float32)  # (K,) points of each
        agreement = nan.clone()
        if superpoint is not None and vote_support is not None and k:
            share = vote_support.cpu().to(torch.float32)[superpoint.cpu()[has]]
            total = scatter_sum(share, pi[has], k)
            agreement = torch.where(size > 0, total / size.clamp_min(1), nan)
        seen_frames = torch.full((k,), -1, dtype=torch.int64)
        if seen is not None and seen.frames and k:
            counts = seen.counts(pi, k)  # (T, K)
            need = torch.clamp(
                (self.seen_fraction * counts.max(0).values.to(torch.float64)).ceil().long(),
                min=self.min_seen_points,
            )
            seen_frames = (counts >= need[None, :]).sum(0)
        retention = nan.clone()
        if group_points is not None and k:
            if group_points.shape != (k,):
                raise InputError(
                    f"group_points must be ({k},), one per instance; got {tuple(group_points.shape)}"
                )
            total = group_points.cpu().to(torch.float32)
            retention = torch.where(total > 0, (size / total.clamp_min(1)).clamp(max=1), nan)
        return InstanceSupport(
            best.score.cpu().to(torch.float32), masks, seen_frames, conf, agreement, retention
        )

    def __call__(
        self,
        point_instance: Tensor,
        best: BestView,
        superpoint: Tensor | None = None,
        vote_support: Tensor | None = None,
        seen: SeenFrames | None = None,
        group_points: Tensor | None = None,
    ) -> Tensor:
        """(K,) float32 confidence of each instance by ``method`` (arguments as ``support``'s).

        Raises:
            InputError: the method needs evidence that was not given (the 2D masks' support, the
                votes, or the frames' visibility).
        """
        if self.method == "uniform":
            return torch.ones(best.num_groups)
        if self.method == "eq5":
            return best.score.cpu().to(torch.float32)
        self.last_support = self.support(
            point_instance, best, superpoint, vote_support, seen, group_points
        )
        return scores_of(self.last_support, self.method)


def scores_of(support: InstanceSupport, method: str) -> Tensor:
    """(K,) float32 scores of ``method`` from the instances' evidence (what ``ScoreStage``
    returns; the experiments score every method from one run's evidence with it).

    Raises:
        InputError: the method needs evidence ``support`` lacks.

    Example:
        >>> t = torch.tensor
        >>> s = InstanceSupport(t([5.0, 9.0]), t([4, 1]), t([5, 1]), t([0.8, 0.9]), t([1.0, 0.5]))
        >>> scores_of(s, "views").tolist(), scores_of(s, "support").tolist()
        ([4.0, 1.0], [2.0, 0.5])
    """
    check("score.method", ScoreMethod, method)
    k = support.eq5.shape[0]
    if method == "uniform":
        return torch.ones(k)
    if method == "eq5":
        return support.eq5.to(torch.float32)
    views = torch.where(support.masks >= 0, support.masks.to(torch.float32), math.nan)
    retention = torch.full((k,), math.nan) if support.retention is None else support.retention
    out = {
        "detection": support.detection,
        "confidence": support.confidence,
        "agreement": support.agreement,
        "views": views,
        "support": views.sqrt() * support.agreement,
        "retention": retention,
        "support_retention": views.sqrt() * support.agreement * retention.sqrt(),
    }[method]
    if k and bool(torch.isnan(out).all()):
        raise InputError(
            f"score.method={method} has no evidence to work with here (the masks' support, the votes, "
            "the merged groups' sizes or the frames' visibility are missing: this pipeline or "
            "mode does not provide them); use score.method=eq5 or uniform"
        )
    return torch.nan_to_num(out, nan=0.0).to(torch.float32)
