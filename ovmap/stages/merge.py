"""The merge stage: per-frame 3D mask groups → the scene's merged groups (pairwise tree merge)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import Groups
from ovmap.ops.merge import TreeMerger, check_merge_args, merge_tree, refine_voxel


class MergeStage:
    """Merges frames' groups pairwise (2t, 2t+1) level by level, then optionally refines them.

    The pipeline either streams (``merger = stage.start()``, ``merger.push(groups)`` per frame,
    ``stage.refine(merger.finish(), points)``) or calls ``stage(frames_groups, points)``; both
    give the same groups.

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

    def __init__(
        self,
        rule: str = "ovmap",
        threshold: float | None = None,
        refine_voxel: float | None = None,
        compare: str = "gt",
        skip_empty_frames: bool = False,
    ):
        self.threshold = check_merge_args(rule, threshold, compare)
        self.rule = rule
        self.compare = compare
        self.skip_empty_frames = bool(skip_empty_frames)
        if refine_voxel is not None and not refine_voxel > 0:
            raise InputError(f"merge.refine_voxel must be > 0 metres or None; got {refine_voxel}")
        self.refine_voxel = refine_voxel

    def start(self) -> TreeMerger:
        """A streaming merger (push one frame's groups at a time, then ``finish()``)."""
        return TreeMerger(
            self.threshold, self.rule, compare=self.compare, skip_empty=self.skip_empty_frames
        )

    def refine(self, groups: Groups, points: Tensor | None) -> Groups:
        """The voxel refinement of merged groups (identity when ``refine_voxel`` is None)."""
        if self.refine_voxel is None:
            return groups
        if points is None:
            raise InputError("merge.refine_voxel is set, so the merge stage needs the points")
        return refine_voxel(groups, points, self.refine_voxel)

    def __call__(self, frames: Sequence[Groups], points: Tensor | None = None) -> Groups:
        """Merges T frames' groups (in frame order) and refines the result.

        Args:
            frames: T canonical ``Groups``, one per frame.
            points: (N, 3) scene cloud, needed only with ``refine_voxel``.
        """
        if self.skip_empty_frames and any(f.num_groups for f in frames):
            frames = [f for f in frames if f.num_groups]
        return self.refine(
            merge_tree(frames, self.threshold, self.rule, compare=self.compare), points
        )
