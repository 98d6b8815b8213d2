"""Dominant group voting inside superpoints: each superpoint takes the group with most votes."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import Groups
from ovmap.ops.scatter import scatter_max, scatter_sum


class VoteResult(NamedTuple):
    """Outcome of the dominant voting.

    Attributes:
        dominant: (S,) int64 dominant group of each superpoint, -1 where no group voted.
        support: (S,) float32 share of the superpoint's votes the dominant group won (0 if none).
    """

    dominant: Tensor
    support: Tensor


def vote_superpoints(superpoint: Tensor, groups: Groups, num_superpoints: int) -> VoteResult:
    """The paper's dominant voting (eq. 4): ms_a' = vote(ms_a ∩ m3D_g).

    Each entry (point p, group g, votes v) of the merged groups gives v votes to g in p's
    superpoint (so a point seen in g from several frames counts several times, as in the
    reference's concatenated point lists). Each superpoint takes the group with the most
    votes; ties go to the lowest group id.

    Args:
        superpoint: (N,) int64 superpoint of each point, in 0..S-1.
        groups: canonical merged groups on the same N points.
        num_superpoints: S.

    Returns:
        ``VoteResult`` with (S,) fields.

    Example:
        >>> from ovmap.ops.groups import make_groups
        >>> g = make_groups(torch.tensor([0, 1, 1, 2]), torch.tensor([0, 0, 1, 1]), torch.ones(2),
        ...                 torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.long))
        >>> r = vote_superpoints(torch.tensor([0, 0, 1, 2]), g, 3)
        >>> r.dominant.tolist(), [round(s, 3) for s in r.support.tolist()]
        ([0, 1, -1], [0.667, 1.0, 0.0])
    """
    if superpoint.ndim != 1:
        raise InputError(f"superpoint must be (N,); got {tuple(superpoint.shape)}")
    n = int(superpoint.shape[0])
    if superpoint.numel() and (
        int(superpoint.min()) < 0 or int(superpoint.max()) >= num_superpoints
    ):
        raise InputError(
            f"superpoint ids must lie in 0..{num_superpoints - 1}; got "
            f"{int(superpoint.min())}..{int(superpoint.max())}"
        )
    if groups.num_entries and int(groups.point_idx.max()) >= n:
        raise InputError(
            f"groups refer to point {int(groups.point_idx.max())} but superpoint has N = {n}"
        )
    device = superpoint.device
    num_groups = max(groups.num_groups, 1)
    key = superpoint.long()[groups.point_idx] * num_groups + groups.group_idx  # (E,)
    pair, inv = torch.unique(key, return_inverse=True)  # (U,) sorted by (superpoint, group)
    weight = scatter_sum(groups.votes, inv, pair.shape[0])  # (U,)
    pair_sp = pair // num_groups
    best, arg = scatter_max(weight, pair_sp, num_superpoints, fill=0)  # (S,), first = lowest g
    total = scatter_sum(weight, pair_sp, num_superpoints)  # (S,)
    dominant = (
        torch.where(arg >= 0, pair[arg.clamp_min(0)] % num_groups, torch.full_like(arg, -1))
        if pair.numel()
        else torch.full((num_superpoints,), -1, dtype=torch.int64, device=device)
    )
    support = torch.where(total > 0, best.float() / total.clamp_min(1).float(), 0.0)
    return VoteResult(dominant, support)


def instances_from_votes(superpoint: Tensor, dominant: Tensor) -> Tensor:
    """Per-point group after voting: every superpoint whose dominant group is g joins instance g.

    Args:
        superpoint: (N,) int64 superpoint of each point, in 0..S-1.
        dominant: (S,) int64 dominant group per superpoint, -1 = none.

    Returns:
        (N,) int64 group of each point, -1 = none (group ids, not yet compacted; see
        ``ovmap.ops.postprocess.relabel_instances``).

    Example:
        >>> instances_from_votes(torch.tensor([0, 0, 1, 2]), torch.tensor([4, -1, 4])).tolist()
        [4, 4, -1, 4]
    """
    if superpoint.ndim != 1 or dominant.ndim != 1:
        raise InputError(
            f"superpoint must be (N,) and dominant (S,); got {tuple(superpoint.shape)} and "
            f"{tuple(dominant.shape)}"
        )
    if superpoint.numel() and int(superpoint.max()) >= dominant.shape[0]:
        raise InputError(
            f"superpoint id {int(superpoint.max())} has no vote (dominant has S = {dominant.shape[0]})"
        )
    return dominant[superpoint.long()]
