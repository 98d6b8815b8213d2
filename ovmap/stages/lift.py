"""The lift stage: a batch of frames' 2D masks → 3D masks on the scene cloud, with scores."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.ops.image import resample_labels
from ovmap.ops.lift import LiftedMasks, keep_masks, lift_masks_by_projection, mask_scores


def labels_on_depth_grid(masks: Masks2D, frame: Frame) -> Tensor:
    """(H, W) labels of ``masks`` (colour grid) on ``frame``'s depth grid (pixel-centre aligned,
    through the colour and depth intrinsics when the grids differ)."""
    if tuple(masks.labels.shape) == frame.image_size:
        return masks.labels
    return resample_labels(masks.labels, frame.image_size, frame.color_K, frame.K)


@dataclass
class LiftResult:
    """Lifted masks of a batch plus each mask's score (paper eq. 5) and source frame index.

    Attributes:
        lifted: the packed (point, mask) pairs.
        scores: (G,) float32 α · pixels + β · points.
        frame_index: (G,) int64 index of each mask's frame in the scene.
    """

    lifted: LiftedMasks
    scores: Tensor
    frame_index: Tensor


class LiftStage:
    """Lifts each frame's masks onto P by projecting P into the frame (depth-consistency test).

    Args:
        depth_tolerance: metres between a point's depth and the pixel's depth to attach (3 cm).
        alpha: weight of the 2D pixel count in the mask score.
        beta: weight of the 3D point count in the mask score.
        min_points: masks attaching fewer points are dropped.
    """

    def __init__(
        self,
        depth_tolerance: float = 0.03,
        alpha: float = 1.0,
        beta: float = 1.0,
        min_points: int = 1,
    ):
        if depth_tolerance <= 0:
            raise InputError(f"lift.depth_tolerance must be > 0 metres; got {depth_tolerance}")
        self.depth_tolerance = depth_tolerance
        self.alpha = alpha
        self.beta = beta
        self.min_points = min_points

    def __call__(
        self,
        points: Tensor,
        frames: list[Frame],
        masks: list[Masks2D],
        depths: list[Tensor] | None = None,
    ) -> LiftResult:
        """Lifts a batch of frames.

        Args:
            points: (N, 3) scene cloud.
            frames: B frames of the batch (same depth size).
            masks: their B label images (colour resolution; sampled onto the depth grid through
                the colour and depth intrinsics, ``ovmap.ops.image.resample_labels``).
            depths: optional B (H, W) depths to use instead of the frames' raw depth.
        """
        if len(frames) != len(masks):
            raise InputError(f"got {len(frames)} frames but {len(masks)} mask sets")
        size = frames[0].image_size
        if any(f.image_size != size for f in frames):
            raise InputError("all frames of a lift batch must share the depth size")
        depth = torch.stack(depths if depths is not None else [f.depth for f in frames])
        labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
        K = torch.stack([f.K for f in frames]).to(points.dtype)
        c2w = torch.stack([f.cam_to_world for f in frames]).to(points.dtype)
        lifted = lift_masks_by_projection(
            points, labels, depth.to(points.dtype), K, c2w, self.depth_tolerance
        )
        if self.min_points > 1:
            lifted = keep_masks(lifted, lifted.point_count >= self.min_points)
        scores = mask_scores(lifted.pixel_count, lifted.point_count, self.alpha, self.beta)
        index = torch.tensor([f.index for f in frames], dtype=torch.int64, device=points.device)
        return LiftResult(lifted, scores, index[lifted.mask_frame])
