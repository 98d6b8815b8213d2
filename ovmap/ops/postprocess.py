"""Instance post-processing: relabelling, small-instance removal."""

from __future__ import annotations

import torch
from torch import Tensor


def relabel_instances(
    point_group: Tensor, num_groups: int, min_points: int
) -> tuple[Tensor, Tensor]:
    """Turns per-point group ids into instances 0..K-1, dropping groups under ``min_points``.

    Args:
        point_group: (N,) int64 group per point, -1 = none.
        num_groups: G, groups are 0..G-1.
        min_points: groups with fewer points are dropped (their points become -1).

    Returns:
        ``(point_instance (N,) int64, kept (K,) int64 group id of each instance)``.

    Example:
        >>> pi, kept = relabel_instances(torch.tensor([2, 2, 0, -1, 2]), 3, min_points=2)
        >>> pi.tolist(), kept.tolist()
        ([0, 0, -1, -1, 0], [2])
    """
    assigned = point_group >= 0
    sizes = torch.bincount(point_group[assigned], minlength=num_groups)  # (G,)
    keep = sizes >= min_points
    new_id = torch.cumsum(keep.long(), 0) - 1
    out = torch.full_like(point_group, -1)
    ok = assigned.clone()
    ok[assigned] = keep[point_group[assigned]]
    out[ok] = new_id[point_group[ok]]
    return out, keep.nonzero().squeeze(1)
