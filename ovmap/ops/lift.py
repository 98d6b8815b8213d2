"""Lifting 2D masks onto the scene cloud: per-frame 3D masks as packed (point, mask) pairs."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.camera import project_to_cameras


class LiftedMasks(NamedTuple):
    """3D masks of a batch of frames, packed like pytorch3d's ragged clouds.

    Masks of all frames are numbered 0..G-1 in (frame, 2D label) order; mask g's points are
    ``point_idx[mask_idx == g]``. A point appears at most once per mask.

    Attributes:
        point_idx: (E,) int64 index into the scene cloud P.
        mask_idx: (E,) int64 mask of each entry, in 0..G-1.
        mask_frame: (G,) int64 batch position of the frame each mask came from.
        mask_label: (G,) int64 the mask's id in its frame's label image (1..M).
        pixel_count: (G,) int64 pixels of the 2D mask.
        point_count: (G,) int64 points of P the mask lifted onto.
    """

    point_idx: Tensor
    mask_idx: Tensor
    mask_frame: Tensor
    mask_label: Tensor
    pixel_count: Tensor
    point_count: Tensor

    @property
    def num_masks(self) -> int:
        return int(self.mask_frame.shape[0])


def lift_masks_by_projection(
    points: Tensor,
    labels: Tensor,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    depth_tolerance: float = 0.03,
) -> LiftedMasks:
    """Attaches 2D masks to the scene points that are visible under them.

    Every point of P is projected into every frame; it joins the mask under its pixel when the
    frame's depth there is valid and agrees with the point's own depth within
    ``depth_tolerance`` (so occluded points and points seen through depth holes are left out).

    Args:
        points: (N, 3) float32 scene cloud P, metres.
        labels: (B, H, W) int mask label images, 0 = none, 1..M = mask.
        depth: (B, H, W) float32 metres, 0 = invalid (raw, synthetic or supplemented).
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``/``labels``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        depth_tolerance: metres a point may differ from the pixel's depth and still attach.

    Returns:
        ``LiftedMasks``; masks that attach no point are left out.

    Example:
        >>> pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])  # the second is occluded
        >>> lab = torch.ones(1, 3, 3, dtype=torch.int32); d = torch.ones(1, 3, 3)
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> lift_masks_by_projection(pts, lab, d, K, torch.eye(4)[None]).point_idx.tolist()
        [0]
    """
    if labels.ndim != 3 or depth.shape != labels.shape:
        raise InputError(
            f"labels and depth must both be (B, H, W); got {tuple(labels.shape)} and {tuple(depth.shape)}"
        )
    b, h, w = depth.shape
    proj = project_to_cameras(points, K, cam_to_world)
    uv = torch.round(proj.uv).long()  # (B, N, 2) nearest pixel centre
    u, v = uv[..., 0], uv[..., 1]
    inside = (proj.z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # (B, N)
    frame, point = inside.nonzero(as_tuple=True)  # (E0,)
    pix = v[frame, point] * w + u[frame, point]
    d = depth.reshape(b, h * w)[frame, pix]
    lab = labels.reshape(b, h * w)[frame, pix].long()
    keep = (d > 0) & ((d - proj.z[frame, point]).abs() <= depth_tolerance) & (lab > 0)
    frame, point, lab = frame[keep], point[keep], lab[keep]  # (E,)

    num_labels = int(labels.max()) + 1 if labels.numel() else 1
    key = frame * num_labels + lab
    mask_keys, mask_idx = torch.unique(key, return_inverse=True)  # (G,), (E,)
    mask_frame, mask_label = mask_keys // num_labels, mask_keys % num_labels
    offsets = torch.arange(b, device=labels.device).view(b, 1) * num_labels
    pixel_hist = torch.bincount(
        (labels.reshape(b, -1).long() + offsets).reshape(-1), minlength=b * num_labels
    )
    pixel_count = pixel_hist.view(b, num_labels)[mask_frame, mask_label]
    point_count = torch.bincount(mask_idx, minlength=mask_keys.shape[0])
    return LiftedMasks(point, mask_idx, mask_frame, mask_label, pixel_count, point_count)


def mask_scores(
    pixel_count: Tensor, point_count: Tensor, alpha: float = 1.0, beta: float = 1.0
) -> Tensor:
    """The paper's 3D mask score (eq. 5): α · pixel count + β · point count, (G,) float32.

    Example:
        >>> mask_scores(torch.tensor([10]), torch.tensor([4]), alpha=0.5, beta=2.0).tolist()
        [13.0]
    """
    return alpha * pixel_count.to(torch.float32) + beta * point_count.to(torch.float32)


def keep_masks(lifted: LiftedMasks, keep: Tensor) -> LiftedMasks:
    """Keeps the masks where ``keep`` (G,) bool is True and renumbers them 0..G'-1.

    Example:
        >>> m = LiftedMasks(*[torch.tensor(x) for x in ([5, 6, 7], [0, 1, 1], [0, 0], [1, 2], [9, 9], [1, 2])])
        >>> keep_masks(m, torch.tensor([False, True])).point_idx.tolist()
        [6, 7]
    """
    new_id = torch.cumsum(keep.long(), 0) - 1
    entry = keep[lifted.mask_idx]
    return LiftedMasks(
        lifted.point_idx[entry],
        new_id[lifted.mask_idx[entry]],
        lifted.mask_frame[keep],
        lifted.mask_label[keep],
        lifted.pixel_count[keep],
        lifted.point_count[keep],
    )
