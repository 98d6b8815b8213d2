"""The merge stage: per-frame 3D mask groups → the scene's merged groups (pairwise tree merge)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.merge import Groups, TreeMerger, check_merge_args, merge_tree, refine_voxel


class MergeStage:
    """Merges frames' groups pairwise (2t, 2t+1) level by level, then optionally refines them.

    The pipeline either streams (``merger = stage.start()``, ``merger.push(groups)`` per frame,
    ``stage.refine(merger.finish(), points)``) or calls ``stage(frames_groups, points)``; both
    give the same groups.

    Args:
        rule: "ovmap" (|a∩b| / max > threshold), "sam3d" (|a∩b| / min >= threshold) or "none"
            (every frame's groups kept side by side).
        threshold: overlap threshold in (0, 1]; None = the rule's default (ovmap 0.3 — the
            released evaluation setting; the build script used 0.2 — sam3d 0.5).
        refine_voxel: voxel edge in metres for the paper's refinement (a quarter of the lift
            voxel, e.g. 0.0075); None = off.
    """

    def __init__(
        self, rule: str = "ovmap", threshold: float | None = None, refine_voxel: float | None = None
    ):
        self.threshold = check_merge_args(rule, threshold)
        self.rule = rule
        if refine_voxel is not None and not refine_voxel > 0:
            raise InputError(f"merge.refine_voxel must be > 0 metres or None; got {refine_voxel}")
        self.refine_voxel = refine_voxel

    def start(self) -> TreeMerger:
        """A streaming merger (push one frame's groups at a time, then ``finish()``)."""
        return TreeMerger(self.threshold, self.rule)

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
        return self.refine(merge_tree(frames, self.threshold, self.rule), points)
