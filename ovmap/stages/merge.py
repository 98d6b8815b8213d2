"""The merge stage: per-frame 3D mask groups → the scene's merged groups (pairwise tree merge)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.consensus import (
    CONSENSUS_THRESHOLD,
    CONTAINED_THRESHOLD,
    DISAPPEAR_POINTS,
    UNDERSEGMENT_THRESHOLD,
    VISIBLE_THRESHOLD,
    ConsensusMerger,
    Evidence,
    check_consensus_args,
)
from ovmap.ops.groups import BestView, Groups
from ovmap.ops.merge import (
    Compare,
    MergeRule,
    MergeThreshold,
    TreeMerger,
    check_merge_args,
    refine_voxel,
)
from ovmap.utils.params import Fraction, Int, Metres, Share, checked


@dataclass
class MergedGroups:
    """What the merge stage hands on: the scene's merged 3D mask groups, each with its best view.

    Field for field the op-level ``ovmap.ops.groups.Groups`` the merge ops work on (canonical
    order: sorted by group, then point, no repeated pair), as the stage's own record so the vote
    stage and the pipeline read a named hand-off; ``as_groups()`` gives the op view back.
    ``best`` holds each group's winning view: the highest eq. 5 score over the masks merged into
    it (scored by ``ovmap.ops.lift.mask_scores``, compared by ``BestView.better``), with that
    mask's frame and 2D label.

    Attributes:
        point_idx: (E,) int64 index into P of each entry.
        group_idx: (E,) int64 group of each entry, in 0..G-1, non-decreasing.
        votes: (E,) int64 >= 1, how often the point was put in the group (the vote weights).
        best: the G groups' ``BestView``: ``score`` (G,) float32, ``frame`` (G,) int64 scene
            frame index, ``label`` (G,) int64 2D mask id in that frame.
    """

    point_idx: Tensor
    group_idx: Tensor
    votes: Tensor
    best: BestView

    @staticmethod
    def from_groups(groups: Groups) -> MergedGroups:
        """The record of the merge ops' ``Groups``."""
        return MergedGroups(groups.point_idx, groups.group_idx, groups.votes, groups.best)

    def as_groups(self) -> Groups:
        """The op-level ``Groups`` (a NamedTuple view for ``ovmap.ops``)."""
        return Groups(self.point_idx, self.group_idx, self.votes, self.best)

    @property
    def num_groups(self) -> int:
        """G."""
        return self.best.num_groups

    def group_points(self, groups: Tensor | None = None) -> Tensor:
        """Points of each group (entries: no point repeats within a group): (G,) int64, or those
        of ``groups`` (any shape of group ids, e.g. the post-process's ``source``)."""
        counts = torch.bincount(self.group_idx, minlength=self.num_groups)
        return counts if groups is None else counts[groups.to(counts.device)]


class MergeStage:
    """Merges frames' groups pairwise (2t, 2t+1) level by level, then optionally refines them.

    The pipeline either streams (``merger = stage.start()``, ``merger.push(groups)`` per frame,
    ``stage.refine(merger.finish(), points)``) or calls ``stage(frames_groups, points)``; both
    give the same ``MergedGroups``.

    Args:
        rule: the overlap ratio — ``ovmap`` |a∩b| / max (the paper's OR, eq. 2),
            ``min_ratio`` |a∩b| / min (SAM3D's ratio on OV-MAP's one-to-one tree; SAM3D's own
            algorithm is ``merge=sam3d``), ``iou`` — or ``none`` (every frame's groups kept
            side by side).
        threshold: overlap threshold in (0, 1]; None = the rule's default (ovmap 0.3 — the
            released evaluation setting; the build script used 0.2 — min_ratio 0.5).
        refine_voxel: voxel edge in metres for the paper's refinement (a quarter of the lift
            voxel, e.g. 0.0075); None = off.
        compare: ``gt`` ratio > threshold (the paper's eq. 3) or ``ge`` ratio >= threshold
            (the released code).
        skip_empty_frames: frames that lift no group are left out of the tree, so the pairing
            runs over the frames that have some (the released code, which drops a frame whose
            filtered cloud is empty); False = they stay as empty leaves (pairing by frame order).
    """

    @checked("merge")
    def __init__(
        self,
        rule: MergeRule = "ovmap",
        threshold: MergeThreshold | None = None,
        refine_voxel: Metres | None = None,
        compare: Compare = "gt",
        skip_empty_frames: bool = False,
    ):
        self.threshold = check_merge_args(rule, threshold, compare)
        self.rule = rule
        self.compare = compare
        self.skip_empty_frames = bool(skip_empty_frames)
        self.refine_voxel = refine_voxel

    def start(self) -> TreeMerger:
        """A streaming merger (push one frame's groups at a time, then ``finish()``)."""
        return TreeMerger(
            self.threshold, self.rule, compare=self.compare, skip_empty=self.skip_empty_frames
        )

    def refine(self, groups: Groups, points: Tensor | None) -> MergedGroups:
        """The stage's record of the tree's merged groups, after the voxel refinement
        (none when ``refine_voxel`` is None).

        Args:
            groups: the merged ``Groups`` (``merger.finish()``).
            points: (N, 3) scene cloud, needed only with ``refine_voxel``.
        """
        if self.refine_voxel is None:
            return MergedGroups.from_groups(groups)
        if points is None:
            raise InputError("merge.refine_voxel is set, so the merge stage needs the points")
        return MergedGroups.from_groups(refine_voxel(groups, points, self.refine_voxel))

    def __call__(
        self,
        frames: Sequence[Groups],
        points: Tensor | None = None,
        superpoint: Tensor | None = None,
    ) -> MergedGroups:
        """Merges T frames' groups (in frame order) and refines the result.

        Args:
            frames: T canonical ``Groups``, one per frame (``ovmap.stages.lift.groups_per_frame``).
            points: (N, 3) scene cloud, needed only with ``refine_voxel``.
            superpoint: unread (the tree reads no superpoints; the interface is
                ``ConsensusMergeStage``'s).
        """
        if not frames:
            raise InputError("the merge stage needs at least one frame's groups; got none")
        merger = self.start()
        for groups in frames:
            merger.push(groups)
        return self.refine(merger.finish(), points)


class ConsensusMergeStage:
    """MaskClustering's view-consensus clustering of every frame's masks at once
    (``ovmap.ops.consensus``) in place of OV-MAP's pairwise tree (``merge=consensus``).

    Same interface as ``MergeStage`` (``start`` / ``refine`` / ``__call__``), so the OV-MAP
    pipeline and live mapping run it unchanged; the groups go on to OV-MAP's refinement,
    superpoint voting and post-processing. It holds every frame's lifted masks until the end
    (the tree holds O(log T) nodes), and live mapping re-clusters them at each snapshot.

    Args:
        visible_threshold: share of a mask's points a frame must label to see it (0.3).
        contained_threshold: share of those one mask must hold to contain it (0.8).
        undersegment_threshold: share of its visible frames in which a mask may be split before
            it counts as under-segmented (0.3).
        consensus_threshold: view consensus rate that joins two nodes (0.9).
        disappear_points: a frame labelling this many of a mask's points sees it whatever the
            share (the release's hard-coded 500).
        refine_voxel: as ``MergeStage``'s (None = off).
        skip_empty_frames: as ``MergeStage``'s (no effect on the clusters).
        evidence: which of a mask's points the observations read: ``all`` (the release) or
            ``superpoint`` (only those in superpoints where the mask holds the most of its
            frame's labelled points: ``ovmap.ops.consensus.superpoint_evidence``; the merger's
            ``finish`` and the stage's call then take the superpoints).
    """

    @checked("merge")
    def __init__(
        self,
        visible_threshold: Fraction = VISIBLE_THRESHOLD,
        contained_threshold: Fraction = CONTAINED_THRESHOLD,
        undersegment_threshold: Fraction = UNDERSEGMENT_THRESHOLD,
        consensus_threshold: Share = CONSENSUS_THRESHOLD,
        disappear_points: Int = DISAPPEAR_POINTS,
        refine_voxel: Metres | None = None,
        skip_empty_frames: bool = False,
        evidence: Evidence = "all",
    ):
        self.evidence = evidence
        self.args = check_consensus_args(
            visible_threshold,
            contained_threshold,
            undersegment_threshold,
            consensus_threshold,
            disappear_points,
        )
        self.refine_voxel = refine_voxel
        self.skip_empty_frames = bool(skip_empty_frames)

    def start(self) -> ConsensusMerger:
        """A streaming merger (push one frame's groups at a time, then ``finish()``)."""
        return ConsensusMerger(
            *self.args, skip_empty=self.skip_empty_frames, evidence=self.evidence
        )

    refine = MergeStage.refine

    def __call__(
        self,
        frames: Sequence[Groups],
        points: Tensor | None = None,
        superpoint: Tensor | None = None,
    ) -> MergedGroups:
        """Clusters T frames' groups (in frame order) and refines the result
        (``superpoint``: (N,) superpoint ids, needed with ``evidence="superpoint"``)."""
        if not frames:
            raise InputError("the consensus merge needs at least one frame's groups; got none")
        merger = self.start()
        for f in frames:
            merger.push(f)
        return self.refine(merger.finish(superpoint), points)
