"""Packed 3D mask groups on the scene cloud P, and the best view (paper eq. 5) each carries.

Groups travel packed (``Groups``): a flat list of (point, group) entries, each with a vote count,
kept in **canonical order** — sorted by group, then by point, with no repeated (group, point)
pair. Every op on groups returns canonical groups when given canonical groups, so a group's
entries are one contiguous run and its size (unique points) is a ``bincount`` of ``group_idx``.
Each group carries one ``BestView`` record: the score α·pixels + β·points of its best 2D mask
(eq. 5), that mask's frame and its label; merging keeps the higher-scored record (paper III-C).

Where eq. 5 lives: the score is computed in one place, ``ovmap.ops.lift.mask_scores``, called by
the lift stage; ``ovmap.stages.lift.LiftResult.best`` makes each lifted mask's ``BestView``; the
merge ops only carry and compare these records (``BestView.better``); the pipeline reads the
winners from the merge stage's ``MergedGroups.best`` into ``InstanceMap.scores / best_view /
best_label``, which the embed stage (``ovmap.embed.stage``) crops.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.scatter import scatter_sum


class BestView(NamedTuple):
    """Each group's best view (paper eq. 5), one record per group, carried through merging, with
    the group's support across views (what ``score.method`` options other than the paper's read).

    Attributes:
        score: (G,) float32 α · pixel count + β · point count of the group's best 2D mask.
        frame: (G,) int64 scene frame index of that mask.
        label: (G,) int64 that mask's id in its frame's label image (1..M).
        masks: (G,) int64 2D masks merged into the group (one per frame: a frame's masks are
            distinct groups and merging matches groups one to one), or None when unknown.
        confidence: (G,) float32 sum of those masks' 2D confidences (``Masks2D.scores``), or
            None when unknown.
    """

    score: Tensor
    frame: Tensor
    label: Tensor
    masks: Tensor | None = None
    confidence: Tensor | None = None

    @property
    def num_groups(self) -> int:
        return int(self.score.shape[0])

    @property
    def has_support(self) -> bool:
        """Whether ``masks`` and ``confidence`` are known."""
        return self.masks is not None and self.confidence is not None

    @staticmethod
    def empty(device: torch.device | str | None = None) -> BestView:
        """No record (G = 0).

        Example:
            >>> BestView.empty().num_groups
            0
        """
        z = torch.zeros(0, dtype=torch.int64, device=device)
        return BestView(torch.zeros(0, device=device), z, z, z, torch.zeros(0, device=device))

    def _map(self, fn) -> BestView:
        return BestView(*(None if t is None else fn(t) for t in self))

    def to(self, device: torch.device | str) -> BestView:
        """The same records on ``device``."""
        return self._map(lambda t: t.to(device))

    def take(self, idx: Tensor) -> BestView:
        """The records of groups ``idx`` (G',) int64.

        Example:
            >>> bv = BestView(torch.tensor([1.0, 5.0]), torch.tensor([3, 4]), torch.tensor([1, 2]))
            >>> bv.take(torch.tensor([1])).frame.tolist()
            [4]
        """
        return self._map(lambda t: t[idx])

    @staticmethod
    def cat(views: Sequence[BestView]) -> BestView:
        """The records of several group sets, one after the other (support only when all have
        it)."""
        support = all(v.has_support for v in views)
        return BestView(
            torch.cat([v.score for v in views]),
            torch.cat([v.frame for v in views]),
            torch.cat([v.label for v in views]),
            torch.cat([v.masks for v in views]) if support else None,
            torch.cat([v.confidence for v in views]) if support else None,
        )

    @staticmethod
    def better(a: BestView, b: BestView) -> BestView:
        """Element-wise the higher-scored record (``a`` on ties): a merged group keeps the higher
        score with its frame and label (paper III-C). Missing sides score ``-inf``. The support
        fields are left out (``merged`` adds them).

        Example:
            >>> a = BestView(torch.tensor([2.0, 1.0]), torch.tensor([0, 0]), torch.tensor([1, 1]))
            >>> b = BestView(torch.tensor([2.0, 3.0]), torch.tensor([9, 9]), torch.tensor([5, 5]))
            >>> BestView.better(a, b).frame.tolist()
            [0, 9]
        """
        from_a = a.score >= b.score
        return BestView(
            torch.where(from_a, a.score, b.score).to(torch.float32),
            torch.where(from_a, a.frame, b.frame),
            torch.where(from_a, a.label, b.label),
        )

    @staticmethod
    def merged(a: BestView, b: BestView, has_a: Tensor, has_b: Tensor) -> BestView:
        """The records of groups merged from a side of ``a`` and one of ``b`` (either may be
        missing: ``has_a`` / ``has_b`` (G,) bool): the better best view (``better``, a missing
        side never wins) and the two sides' support added.

        Example:
            >>> t = torch.tensor
            >>> a = BestView(t([2.0, 1.0]), t([0, 0]), t([1, 1]), t([1, 2]), t([0.5, 1.5]))
            >>> b = BestView(t([3.0, 9.0]), t([9, 9]), t([5, 5]), t([1, 1]), t([0.25, 0.75]))
            >>> m = BestView.merged(a, b, t([True, True]), t([True, False]))
            >>> m.frame.tolist(), m.masks.tolist(), m.confidence.tolist()
            ([9, 0], [2, 2], [0.75, 1.5])
        """
        inf = float("-inf")
        best = BestView.better(
            a._replace(score=torch.where(has_a, a.score, inf)),
            b._replace(score=torch.where(has_b, b.score, inf)),
        )
        if not (a.has_support and b.has_support):
            return best
        return best._replace(
            masks=torch.where(has_a, a.masks, 0) + torch.where(has_b, b.masks, 0),
            confidence=(
                torch.where(has_a, a.confidence, 0.0) + torch.where(has_b, b.confidence, 0.0)
            ).to(torch.float32),
        )


class Groups(NamedTuple):
    """Packed 3D mask groups on the scene cloud P, in canonical order (see the module doc).

    Attributes:
        point_idx: (E,) int64 index into P of each entry.
        group_idx: (E,) int64 group of each entry, in 0..G-1, non-decreasing.
        votes: (E,) int64 >= 1, how often the point was put in the group (merged point lists are
            concatenated with duplicates kept, so votes add up).
        best: each group's ``BestView`` (G records).
    """

    point_idx: Tensor
    group_idx: Tensor
    votes: Tensor
    best: BestView

    @property
    def num_groups(self) -> int:
        return self.best.num_groups

    @property
    def num_entries(self) -> int:
        return int(self.point_idx.shape[0])

    @property
    def score(self) -> Tensor:
        """(G,) float32 ``best.score``."""
        return self.best.score

    @property
    def best_frame(self) -> Tensor:
        """(G,) int64 ``best.frame``."""
        return self.best.frame

    @property
    def best_label(self) -> Tensor:
        """(G,) int64 ``best.label``."""
        return self.best.label

    def sizes(self) -> Tensor:
        """(G,) int64 number of unique points of each group."""
        ptr = group_offsets(self.group_idx, self.num_groups)
        return ptr[1:] - ptr[:-1]


def groups_nbytes(nodes: Sequence[Groups]) -> int:
    """Bytes of the tensors ``nodes`` keep (entries and best-view records): what a merger holds.

    Example:
        >>> z = torch.zeros(2, dtype=torch.int64)
        >>> groups_nbytes([Groups(z, z, z, BestView(torch.ones(1), z[:1], z[:1]))])
        68
    """
    return sum(
        t.element_size() * t.numel()
        for g in nodes
        for t in (g.point_idx, g.group_idx, g.votes, *(b for b in g.best if b is not None))
    )


def make_groups(
    point_idx: Tensor,
    group_idx: Tensor,
    score: Tensor,
    best_frame: Tensor,
    best_label: Tensor,
    votes: Tensor | None = None,
) -> Groups:
    """Builds canonical ``Groups`` from entries in any order, folding repeated pairs into votes.

    Args:
        point_idx: (E,) int64 point of each entry.
        group_idx: (E,) int64 group of each entry in 0..G-1.
        score: (G,) group scores.
        best_frame: (G,) int64 frame of each group's best view.
        best_label: (G,) int64 2D mask id in that view.
        votes: (E,) int64 votes of each entry; 1 each when None.

    Example:
        >>> g = make_groups(torch.tensor([4, 2, 4]), torch.tensor([0, 0, 0]), torch.ones(1),
        ...                 torch.tensor([7]), torch.tensor([1]))
        >>> g.point_idx.tolist(), g.votes.tolist()
        ([2, 4], [1, 2])
    """
    num_groups = int(score.shape[0])
    if point_idx.shape != group_idx.shape or point_idx.ndim != 1:
        raise InputError(
            "point_idx and group_idx must be (E,) of one length; "
            f"got {tuple(point_idx.shape)} and {tuple(group_idx.shape)}"
        )
    if best_frame.shape != (num_groups,) or best_label.shape != (num_groups,):
        raise InputError(
            f"score, best_frame and best_label must all be (G,); got {tuple(score.shape)}, "
            f"{tuple(best_frame.shape)} and {tuple(best_label.shape)}"
        )
    if point_idx.numel() and (
        int(group_idx.min()) < 0 or int(group_idx.max()) >= num_groups or int(point_idx.min()) < 0
    ):
        raise InputError(f"group_idx must lie in 0..{num_groups - 1} and point_idx be >= 0")
    if votes is None:
        votes = torch.ones_like(point_idx)
    point, group, votes = fold_entries(point_idx.long(), group_idx.long(), votes.long())
    return Groups(
        point, group, votes, BestView(score.to(torch.float32), best_frame.long(), best_label.long())
    )


def empty_groups(device: torch.device | str | None = None) -> Groups:
    """Groups with no group and no entry.

    Example:
        >>> empty_groups().num_groups
        0
    """
    z = torch.zeros(0, dtype=torch.int64, device=device)
    return Groups(z, z, z, BestView.empty(device))


def concat_groups(groups: Sequence[Groups]) -> Groups:
    """Concatenates several ``Groups`` into one, renumbering groups in order (no merging).

    Example:
        >>> a = make_groups(torch.tensor([1]), torch.tensor([0]), torch.ones(1), torch.tensor([0]), torch.tensor([1]))
        >>> concat_groups([a, a]).group_idx.tolist()
        [0, 1]
    """
    if not groups:
        raise InputError("concat_groups needs at least one Groups")
    offsets = np.cumsum([0] + [g.num_groups for g in groups[:-1]]).tolist()
    return Groups(
        torch.cat([g.point_idx for g in groups]),
        torch.cat([g.group_idx + off for g, off in zip(groups, offsets)]),
        torch.cat([g.votes for g in groups]),
        BestView.cat([g.best for g in groups]),
    )


def check_groups(groups: Groups, name: str = "groups") -> None:
    """Raises ``InputError`` unless ``groups`` is well-formed and canonical.

    Example:
        >>> check_groups(empty_groups())
    """
    e, g = groups.point_idx.shape, groups.score.shape
    if len(e) != 1 or groups.group_idx.shape != e or groups.votes.shape != e:
        raise InputError(
            f"{name}: point_idx, group_idx and votes must be (E,) of one length; got "
            f"{tuple(e)}, {tuple(groups.group_idx.shape)} and {tuple(groups.votes.shape)}"
        )
    if len(g) != 1 or groups.best_frame.shape != g or groups.best_label.shape != g:
        raise InputError(
            f"{name}: score, best_frame and best_label must be (G,) of one length; got "
            f"{tuple(g)}, {tuple(groups.best_frame.shape)} and {tuple(groups.best_label.shape)}"
        )
    if groups.point_idx.numel() == 0:
        return
    grp, pt = groups.group_idx, groups.point_idx
    if int(grp.min()) < 0 or int(grp.max()) >= g[0] or int(pt.min()) < 0:
        raise InputError(f"{name}: group_idx must lie in 0..G-1 (G = {g[0]}) and point_idx >= 0")
    if int(groups.votes.min()) < 1:
        raise InputError(f"{name}: votes must be >= 1")
    step_g, step_p = grp[1:] - grp[:-1], pt[1:] - pt[:-1]
    if bool(((step_g < 0) | ((step_g == 0) & (step_p <= 0))).any()):
        raise InputError(
            f"{name}: entries must be sorted by (group, point) without repeats; "
            "build groups with make_groups"
        )


def group_offsets(group_idx: Tensor, num_groups: int) -> Tensor:
    """(G+1,) CSR offsets of canonical entries: group g's entries are ptr[g]:ptr[g+1].

    Example:
        >>> group_offsets(torch.tensor([0, 0, 2]), 3).tolist()
        [0, 2, 2, 3]
    """
    bounds = torch.arange(num_groups + 1, device=group_idx.device)
    return torch.searchsorted(group_idx, bounds)  # entries are sorted by group


def fold_entries(point: Tensor, group: Tensor, votes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sorts entries by (group, point) and sums the votes of repeated pairs.

    Example:
        >>> p, g, v = fold_entries(torch.tensor([5, 1, 5]), torch.tensor([0, 0, 0]), torch.ones(3, dtype=torch.long))
        >>> p.tolist(), v.tolist()
        ([1, 5], [1, 2])
    """
    if point.numel() == 0:
        return point, group, votes
    n = int(point.max()) + 1
    key, inv = torch.unique(group * n + point, return_inverse=True)  # (E',) sorted
    return key % n, key // n, scatter_sum(votes, inv, key.shape[0])


def carry_groups(groups: Groups, source: Tensor, num_source: int) -> Groups:
    """The groups carried to another point set: target point t joins every group its source
    point ``source[t]`` is in, with that entry's votes (a live map's groups on its grown cloud
    carried to the mesh fused beside it).

    Args:
        groups: canonical groups on the ``num_source`` source points.
        source: (M,) int64 source point of each target point, in 0..num_source-1, or -1 = none
            (the target joins no group).
        num_source: N, the source points.

    Returns:
        Canonical groups on the M target points, the same G groups and best views (a group whose
        source points no target takes keeps its record and no entry).

    Example:
        >>> g = make_groups(torch.tensor([0, 1, 1]), torch.tensor([0, 0, 1]), torch.ones(2),
        ...                 torch.zeros(2, dtype=torch.int64), torch.ones(2, dtype=torch.int64))
        >>> c = carry_groups(g, torch.tensor([1, -1, 0, 1]), 2)
        >>> c.point_idx.tolist(), c.group_idx.tolist()
        ([0, 2, 3, 0, 3], [0, 0, 0, 1, 1])
    """
    source = source.to(groups.point_idx.device, torch.int64)
    if source.ndim != 1 or (source.numel() and int(source.max()) >= num_source):
        raise InputError(
            f"carry_groups: source must be (M,) ids below {num_source} or -1; got shape "
            f"{tuple(source.shape)}"
        )
    m = source.shape[0]
    target = (source >= 0).nonzero().squeeze(1)  # (M',) targets with a source
    src = source[target]
    order = torch.argsort(src, stable=True)
    target, src = target[order], src[order]  # targets grouped by source point
    counts = torch.bincount(src, minlength=num_source)  # (N,) targets per source point
    starts = torch.cumsum(counts, 0) - counts
    n = counts[groups.point_idx]  # (E,) targets of each entry's point
    entry = torch.repeat_interleave(torch.arange(n.shape[0], device=n.device), n)  # (E',)
    within = torch.arange(entry.shape[0], device=n.device) - (torch.cumsum(n, 0) - n)[entry]
    point = target[starts[groups.point_idx[entry]] + within]
    group = groups.group_idx[entry]
    # each target has one source, so (group, target) pairs stay unique; sort them canonically
    order = torch.argsort(group * max(m, 1) + point)
    return Groups(point[order], group[order], groups.votes[entry][order], groups.best)
