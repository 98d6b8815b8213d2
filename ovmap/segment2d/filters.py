"""The reference code's 2D mask filters (score cut, image-border rule) as pure functions."""

from __future__ import annotations

import torch
from torch import Tensor

from ovmap.data.types import Masks2D
from ovmap.errors import InputError


def border_band(height: int, width: int, border_frac: float, device=None) -> Tensor:
    """(H, W) bool band along the image edges, ``int(border_frac·H)`` rows at the top and
    bottom and ``int(border_frac·W)`` columns at the left and right (truncated, as the released
    OV-MAP code's ``remove_group_ids_near_edge``: 9 rows and 12 columns at 640×480).

    Example:
        >>> border_band(4, 5, 0.25).int().tolist()
        [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]
    """
    rows, cols = int(border_frac * height), int(border_frac * width)
    band = torch.zeros(height, width, dtype=torch.bool, device=device)
    band[:rows] = True
    band[height - rows :] = True
    band[:, :cols] = True
    band[:, width - cols :] = True
    return band


def filter_masks(
    masks: Masks2D,
    min_score: float = 0.7,
    border_frac: float = 0.02,
    max_border_ratio: float = 0.7,
) -> Masks2D:
    """Drops low-scoring masks and masks lying mostly in the image border, then relabels.

    A mask is kept when ``score >= min_score`` and at most ``max_border_ratio`` of its pixels
    lie in the border band (``border_band``: ``border_frac`` × the image size on each edge).
    Kept masks are renumbered 1..M' in their original order; a dropped mask's pixels become 0.
    A mask id with no pixels counts as 0 % border.

    Args:
        masks: labels (H, W) int32 0..M and scores (M,) float32.
        min_score: lowest score kept (the reference code's 0.7).
        border_frac: border band width as a fraction of H (rows) and W (columns).
        max_border_ratio: largest kept fraction of a mask's area inside the band.

    Returns:
        ``Masks2D`` with labels (H, W) int32 0..M' and scores (M',) float32.

    Example:
        >>> labels = torch.tensor([[1, 1, 0, 0], [0, 2, 2, 0], [0, 3, 3, 0]], dtype=torch.int32)
        >>> out = filter_masks(Masks2D(labels, torch.tensor([0.875, 0.5, 0.75])), border_frac=0.0)
        >>> out.labels.tolist(), out.scores.tolist()
        ([[1, 1, 0, 0], [0, 0, 0, 0], [0, 2, 2, 0]], [0.875, 0.75])
    """
    if not isinstance(masks, Masks2D):
        raise InputError(f"filter_masks expects Masks2D; got {type(masks).__name__}")
    if not 0.0 <= border_frac <= 0.5:
        raise InputError(f"border_frac must be in [0, 0.5]; got {border_frac}")
    if not 0.0 <= max_border_ratio <= 1.0:
        raise InputError(f"max_border_ratio must be in [0, 1]; got {max_border_ratio}")
    labels, scores = masks.labels, masks.scores
    num = masks.num_masks
    height, width = labels.shape
    if (border_frac == 0 or max_border_ratio == 1) and bool((scores >= min_score).all()):
        return masks  # nothing to drop: the renumbering would be the identity
    flat = labels.flatten().long()
    area = torch.bincount(flat, minlength=num + 1)[1:]  # (M,)
    band = border_band(height, width, border_frac, labels.device).flatten()
    in_band = torch.bincount(flat[band], minlength=num + 1)[1:]  # (M,)
    keep = (scores >= min_score) & (in_band <= max_border_ratio * area)  # (M,)
    kept = torch.nonzero(keep).flatten()  # (M',)
    lut = torch.zeros(num + 1, dtype=torch.int32, device=labels.device)
    lut[kept + 1] = torch.arange(1, kept.numel() + 1, dtype=torch.int32, device=labels.device)
    return Masks2D(labels=lut[flat].view(height, width), scores=scores[kept].contiguous())
