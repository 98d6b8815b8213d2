"""The vote stage: merged groups + superpoints → one group per point (dominant voting)."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import Groups
from ovmap.ops.vote import instances_from_votes, vote_superpoints
from ovmap.stages.merge import MergedGroups


@dataclass
class VotedGroups:
    """What the vote stage hands on: the voted map, every superpoint given to one merged group.

    Attributes:
        point_group: (N,) int64 dominant group of each point's superpoint, -1 = none.
        dominant: (S,) int64 dominant group per superpoint, -1 = none.
        support: (S,) float32 share of each superpoint's votes its dominant group won.
    """

    point_group: Tensor
    dominant: Tensor
    support: Tensor


class VoteStage:
    """Assigns every superpoint its dominant merged group; superpoints of group g form instance g."""

    def __call__(
        self,
        superpoint: Tensor,
        groups: MergedGroups | Groups,
        num_superpoints: int | None = None,
    ) -> VotedGroups:
        """Votes (paper eq. 4, ``ovmap.ops.vote.vote_superpoints``).

        Args:
            superpoint: (N,) int64 superpoint per point, 0..S-1 (``Superpoints.superpoint``).
            groups: the merged groups on the same N points: the merge stage's ``MergedGroups``,
                or the op-level ``Groups`` they are field for field.
            num_superpoints: S; defaults to ``superpoint.max() + 1``.
        """
        if superpoint.ndim != 1 or superpoint.numel() == 0:
            raise InputError(f"superpoint must be a non-empty (N,); got {tuple(superpoint.shape)}")
        if num_superpoints is None:
            num_superpoints = int(superpoint.max()) + 1
        if isinstance(groups, MergedGroups):
            groups = groups.as_groups()
        votes = vote_superpoints(superpoint, groups, num_superpoints)
        return VotedGroups(
            instances_from_votes(superpoint, votes.dominant), votes.dominant, votes.support
        )
