"""The SAM3D merge stage: SAM3D's released merge (frame clouds → pairwise tree → scene labels)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.depth import reread_depth
from ovmap.ops.sam3d import (
    CloudTreeMerger,
    FrameClouds,
    LabelledCloud,
    ensemble_superpoints,
    frame_clouds,
    remove_small_groups,
    renumber_groups,
    transfer_labels,
)
from ovmap.utils.params import Count, DepthScale, Positive, Share, checked


class SAM3DMergeStage:
    """SAM3D's merge as released (Pointcept/SegmentAnything3D ``sam3d.py``), not OV-MAP's tree.

    Each frame's valid-depth pixels become a cloud voxelized at ``voxel_size``, carrying their
    2D mask ids; the clouds are merged pairwise (2t, 2t+1) level by level by the bidirectional
    group-overlap relabel (many-to-one, merges chain); the merged cloud's groups under
    ``min_group_points`` are dropped and every scene point takes the label of its nearest merged
    point within ``transfer_radius``. With ``ensemble`` the labels are then fused with the
    scene's superpoints (the release's ``pcd_ensemble``, not run by its main script).

    Streaming use (what ``SAM3DPipeline`` does): ``clouds = stage.frame_clouds(...)`` per
    batch, ``merger = stage.start()``, ``merger.push(cloud)`` per non-empty frame cloud, then
    ``stage.finish(merger.finish(), points, superpoint)``; ``stage(clouds, points)`` gives the
    same labels from a list of clouds.

    Args:
        voxel_size: voxel edge of the frame and merged clouds, metres (released: 0.05).
        match_radius: point match distance in voxels (released: 1.5, i.e. 7.5 cm).
        ratio: overlap / min(|a|, |b|) needed to relabel a group (released: 0.5).
        min_group_points: groups under this many points dropped before each pair merge and
            at the end (released: ``th`` = 50).
        transfer_radius: farthest merged point a scene point takes its label from, metres
            (released: 0.6).
        ensemble: fuse with superpoints (released: off; ``pcd_ensemble`` is a separate step).
        ensemble_min_points: SAM3D groups under this many points dropped before the ensemble
            (released: 20).
        ensemble_ratio: overlap / min(|group|, |superpoint|) needed for a superpoint to join
            a group (released: 0.5).
        depth_scale: the depth images' units per metre (ScanNet 1000): the float32 depth is
            re-read as ``round(d · scale) / scale`` in float64 before the unprojection, the value
            the release gets from dividing its uint16 PNG by 1000 (a float32 depth lands up to
            1.5e-7 m off and moves a few points across 5 cm cell faces); None = as given.

    Example:
        >>> import torch
        >>> stage = SAM3DMergeStage(min_group_points=1)
        >>> K = torch.tensor([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]])
        >>> depth, labels = torch.ones(2, 4, 4), torch.ones(2, 4, 4, dtype=torch.int64)
        >>> clouds = stage.frame_clouds(depth, labels, K, torch.eye(4).repeat(2, 1, 1))
        >>> points = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 9.0]])
        >>> stage([clouds.cloud(0), clouds.cloud(1)], points).tolist()
        [0, -1]
    """

    @checked("merge")
    def __init__(
        self,
        voxel_size: Positive = 0.05,
        match_radius: Positive = 1.5,
        ratio: Share = 0.5,
        min_group_points: Count = 50,
        transfer_radius: Positive = 0.6,
        ensemble: bool = False,
        ensemble_min_points: Count = 20,
        ensemble_ratio: Share = 0.5,
        depth_scale: DepthScale | None = None,
    ):
        self.depth_scale = None if depth_scale is None else float(depth_scale)
        self.voxel_size = float(voxel_size)
        self.match_radius = float(match_radius)
        self.ratio = float(ratio)
        self.min_group_points = int(min_group_points)
        self.transfer_radius = float(transfer_radius)
        self.ensemble = bool(ensemble)
        self.ensemble_min_points = int(ensemble_min_points)
        self.ensemble_ratio = float(ensemble_ratio)

    def frame_clouds(
        self, depth: Tensor, labels: Tensor, K: Tensor, cam_to_world: Tensor
    ) -> FrameClouds:
        """A batch's voxelized frame clouds (``ovmap.ops.sam3d.frame_clouds``).

        Args:
            depth: (B, H, W) float32 metres, 0 = invalid.
            labels: (B, H, W) int mask ids on the depth grid, 0 = none.
            K: (B, 3, 3) depth intrinsics.
            cam_to_world: (B, 4, 4) poses.
        """
        if self.depth_scale is not None:  # the release's uint16 / 1000 in float64
            depth = reread_depth(depth, self.depth_scale)
        return frame_clouds(depth, labels, K, cam_to_world, self.voxel_size)

    def start(self) -> CloudTreeMerger:
        """A streaming tree merger (push each non-empty frame cloud in order, then finish)."""
        return CloudTreeMerger(
            self.voxel_size, self.match_radius, self.ratio, self.min_group_points
        )

    def finish(
        self, merged: LabelledCloud, points: Tensor, superpoint: Tensor | None = None
    ) -> Tensor:
        """(N,) int64 label per scene point (-1 = none; none with the ensemble), 0..K-1.

        Args:
            merged: the tree's merged cloud.
            points: (N, 3) scene points, metres.
            superpoint: (N,) int64 superpoint per point; required with ``ensemble``.
        """
        cloud = LabelledCloud(
            merged.coord,
            renumber_groups(remove_small_groups(merged.group, self.min_group_points)),
        )
        labels = transfer_labels(points, cloud, self.transfer_radius)  # (N,)
        if not self.ensemble:
            return labels
        if superpoint is None:
            raise InputError("merge.ensemble=true needs the scene's superpoints")
        return ensemble_superpoints(
            labels, superpoint, self.ensemble_min_points, self.ensemble_ratio
        )

    def __call__(
        self,
        clouds: Sequence[LabelledCloud],
        points: Tensor,
        superpoint: Tensor | None = None,
    ) -> Tensor:
        """Scene labels from T frame clouds in frame order (empty ones are left out)."""
        kept = [c for c in clouds if c.num_points]
        if not kept:
            raise InputError("SAM3D's merge needs at least one frame with valid depth")
        merger = self.start()
        for cloud in kept:
            merger.push(cloud)
        return self.finish(merger.finish(), points, superpoint)

    def __repr__(self) -> str:
        return (
            f"SAM3DMergeStage(voxel_size={self.voxel_size}, match_radius={self.match_radius}, "
            f"ratio={self.ratio}, min_group_points={self.min_group_points}, "
            f"transfer_radius={self.transfer_radius}, ensemble={self.ensemble})"
        )
