"""Merging 3D mask groups across frames: overlap ratios, greedy matching and the pairwise tree.

Groups travel packed (``Groups``): a flat list of (point, group) entries, each with a vote count,
kept in **canonical order** — sorted by group, then by point, with no repeated (group, point)
pair. Every function here returns canonical groups when given canonical groups, so a group's
entries are one contiguous run and its size (unique points) is a ``bincount`` of ``group_idx``.

The CPU hot path (joining two nodes' entries on their points, and taking the union of matched
groups) runs in numba kernels, linear in the entries, the point range and the shared-point
pairs (no sort); on any other device (or with ``backend="torch"``) a sort-based torch path
gives identical results (a test keeps them equal).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numba
import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.scatter import scatter_count, scatter_min, scatter_sum

RULES = ("ovmap", "sam3d", "none")
"""Merge rules: OV-MAP's max-based overlap, SAM3D's min-based overlap, or no merging."""

DEFAULT_THRESHOLD = {"ovmap": 0.3, "sam3d": 0.5, "none": 0.3}
"""Threshold of each rule when none is given (the released OV-MAP evaluation uses 0.3)."""


class Groups(NamedTuple):
    """Packed 3D mask groups on the scene cloud P, in canonical order (see the module doc).

    Attributes:
        point_idx: (E,) int64 index into P of each entry.
        group_idx: (E,) int64 group of each entry, in 0..G-1, non-decreasing.
        votes: (E,) int64 >= 1, how often the point was put in the group (merged point lists are
            concatenated with duplicates kept, so votes add up).
        score: (G,) float32 the group's score (paper eq. 5; the higher one survives a merge).
        best_frame: (G,) int64 scene frame index of the view that gave ``score``.
        best_label: (G,) int64 that view's 2D mask id.
    """

    point_idx: Tensor
    group_idx: Tensor
    votes: Tensor
    score: Tensor
    best_frame: Tensor
    best_label: Tensor

    @property
    def num_groups(self) -> int:
        return int(self.score.shape[0])

    @property
    def num_entries(self) -> int:
        return int(self.point_idx.shape[0])

    def sizes(self) -> Tensor:
        """(G,) int64 number of unique points of each group."""
        ptr = _group_ptr(self.group_idx, self.num_groups)
        return ptr[1:] - ptr[:-1]


class Overlaps(NamedTuple):
    """Sparse overlap counts between the groups of two ``Groups`` a and b.

    Attributes:
        a_idx: (P,) int64 group of a, pairs sorted by (a_idx, b_idx).
        b_idx: (P,) int64 group of b.
        count: (P,) int64 |a_i ∩ b_j| > 0 in unique points (only overlapping pairs are listed).
    """

    a_idx: Tensor
    b_idx: Tensor
    count: Tensor


class Matching(NamedTuple):
    """One-to-one matched pairs, in the order the sequential greedy accepts them.

    Attributes:
        a_idx: (P',) int64 matched group of a.
        b_idx: (P',) int64 its partner in b.
    """

    a_idx: Tensor
    b_idx: Tensor


# ----------------------------------------------------------------------------- construction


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
    point, group, votes = _fold(point_idx.long(), group_idx.long(), votes.long())
    return Groups(
        point, group, votes, score.to(torch.float32), best_frame.long(), best_label.long()
    )


def empty_groups(device: torch.device | str | None = None) -> Groups:
    """Groups with no group and no entry.

    Example:
        >>> empty_groups().num_groups
        0
    """
    z = torch.zeros(0, dtype=torch.int64, device=device)
    return Groups(z, z, z, torch.zeros(0, device=device), z, z)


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
        torch.cat([g.score for g in groups]),
        torch.cat([g.best_frame for g in groups]),
        torch.cat([g.best_label for g in groups]),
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


# ----------------------------------------------------------------------------- overlaps


def overlap_counts(a: Groups, b: Groups, backend: str | None = None) -> Overlaps:
    """|a_i ∩ b_j| in unique points for every pair of groups that share a point.

    A sparse join on the point index: work is linear in the entries plus the number of
    (a entry, b entry) pairs on a shared point (sparse A·Bᵀ), never a dense (G_a, G_b, N) test.

    Args:
        a: canonical groups, G_a of them.
        b: canonical groups, G_b of them, on the same device.
        backend: "numba" (CPU only) or "torch"; None picks numba on CPU, torch elsewhere.

    Returns:
        ``Overlaps`` sorted by (a_idx, b_idx).

    Example:
        >>> a = make_groups(torch.tensor([0, 1, 2, 3]), torch.tensor([0, 0, 1, 1]), torch.ones(2), torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.long))
        >>> b = make_groups(torch.tensor([1, 2, 3]), torch.tensor([0, 0, 0]), torch.ones(1), torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.long))
        >>> ov = overlap_counts(a, b)
        >>> ov.a_idx.tolist(), ov.b_idx.tolist(), ov.count.tolist()
        ([0, 1], [0, 0], [1, 2])
    """
    return _overlaps(a, b, _group_ptr(a.group_idx, a.num_groups), backend)


def _overlaps(a: Groups, b: Groups, ptr_a: Tensor, backend: str | None) -> Overlaps:
    if _use_numba(backend, a.point_idx.device):
        ia, ib, cnt = _overlap_numba(
            _np(ptr_a), _np(a.point_idx), _np(b.point_idx), _np(b.group_idx), b.num_groups
        )
        return Overlaps(torch.from_numpy(ia), torch.from_numpy(ib), torch.from_numpy(cnt))
    return _overlap_torch(a, b)


def overlap_ratio(count: Tensor, size_a: Tensor, size_b: Tensor, rule: str = "ovmap") -> Tensor:
    """Overlap ratio of group pairs, float64 (exact ties: equal fractions give equal doubles).

    ``ovmap``: |a∩b| / max(|a|, |b|) (the paper's OR; a small mask inside a big one scores
    low). ``sam3d``: |a∩b| / min(|a|, |b|) (symmetric "both directions" form of SAM3D's test).

    Args:
        count: (P,) int64 |a_i ∩ b_j| of each pair.
        size_a: (P,) int64 |a_i| (unique points).
        size_b: (P,) int64 |b_j|.
        rule: "ovmap" or "sam3d".

    Example:
        >>> c, sa, sb = torch.tensor([3]), torch.tensor([3]), torch.tensor([12])
        >>> overlap_ratio(c, sa, sb).item(), overlap_ratio(c, sa, sb, rule="sam3d").item()
        (0.25, 1.0)
    """
    if rule == "ovmap":
        denom = torch.maximum(size_a, size_b)
    elif rule == "sam3d":
        denom = torch.minimum(size_a, size_b)
    else:
        raise InputError(f"overlap rule must be ovmap or sam3d; got {rule!r}")
    return count.to(torch.float64) / denom.to(torch.float64)


def greedy_match(a_idx: Tensor, b_idx: Tensor, ratio: Tensor) -> Matching:
    """Greedy one-to-one matching of candidate pairs in descending ratio, vectorised.

    The sequential rule: visit candidates by descending ratio — ties by lower a index, then
    lower b index — and accept a pair when neither of its groups is matched yet.

    Here it runs as rounds: every live candidate that is the best live candidate of both its
    a group and its b group (a *mutual best*) is accepted, then every candidate touching an
    accepted group dies. This gives exactly the sequential result. Proof: (ratio desc, a asc,
    b asc) is a strict total order on candidates. Let e be a mutual best in the live set L.
    Every candidate touching e's groups comes after e, so when the sequential pass reaches e
    both groups are free and e is accepted; after it every candidate touching e is rejected.
    Any other live candidate f that does not touch e sees the same earlier accepted pairs
    touching its own groups whether or not e is in L. So greedy(L) = {e} ∪ greedy(L minus e
    and its touching candidates). Mutual bests of one round share no group (two of them
    sharing a group would each have to precede the other), so they can be removed together,
    and the best candidate of L is always a mutual best, so every round makes progress.

    Args:
        a_idx: (P,) int64 a group of each candidate.
        b_idx: (P,) int64 b group of each candidate.
        ratio: (P,) float ratio of each candidate (higher first).

    Returns:
        ``Matching`` in the sequential acceptance order.

    Example:
        >>> m = greedy_match(torch.tensor([0, 0, 1]), torch.tensor([0, 1, 0]),
        ...                  torch.tensor([0.9, 0.8, 0.95]))
        >>> m.a_idx.tolist(), m.b_idx.tolist()
        ([1, 0], [0, 1])
    """
    p = int(a_idx.shape[0])
    device = a_idx.device
    if p == 0:
        return Matching(a_idx.clone(), b_idx.clone())
    num_a, num_b = int(a_idx.max()) + 1, int(b_idx.max()) + 1
    order = torch.argsort(a_idx * num_b + b_idx, stable=True)
    order = order[torch.argsort(-ratio[order].to(torch.float64), stable=True)]
    ra, rb = a_idx[order], b_idx[order]  # (P,) candidates by rank: position = rank
    rank = torch.arange(p, device=device)
    used_a = torch.zeros(num_a, dtype=torch.bool, device=device)
    used_b = torch.zeros(num_b, dtype=torch.bool, device=device)
    live = rank
    accepted = []
    while live.numel():
        la, lb = ra[live], rb[live]
        best_a, _ = scatter_min(live, la, num_a, fill=p)  # (G_a,) best live rank per a group
        best_b, _ = scatter_min(live, lb, num_b, fill=p)
        take = live[(best_a[la] == live) & (best_b[lb] == live)]
        accepted.append(take)
        used_a[ra[take]] = True
        used_b[rb[take]] = True
        live = live[~(used_a[ra[live]] | used_b[rb[live]])]
    acc = torch.sort(torch.cat(accepted)).values
    return Matching(ra[acc], rb[acc])


# ----------------------------------------------------------------------------- merging


def merge_frame_pair(
    a: Groups,
    b: Groups,
    threshold: float | None = None,
    rule: str = "ovmap",
    backend: str | None = None,
) -> Groups:
    """Merges two nodes of the merge tree (frames 2t and 2t+1, or two merged spans).

    Candidate pairs: ``ovmap`` — |a∩b| / max(|a|, |b|) > threshold (paper eq. 3–4); ``sam3d`` —
    |a∩b| / min(|a|, |b|) >= threshold. Candidates are matched one-to-one greedily in descending
    ratio (ties: lower a index, then lower b index; see ``greedy_match``). A matched pair
    becomes one group: the union of the points with votes added (the reference concatenates
    the point lists keeping duplicates), the higher score, and best_frame/best_label of the
    higher-scored side (a on a tie). Unmatched groups pass through unchanged.

    Output groups, like the reference: matched pairs in acceptance order, then a's unmatched
    groups in order, then b's. ``rule="none"`` concatenates a and b.

    Args:
        a: canonical groups of the earlier node.
        b: canonical groups of the later node (same device).
        threshold: in (0, 1]; None = the rule's default (ovmap 0.3, sam3d 0.5).
        rule: "ovmap", "sam3d" or "none".
        backend: "numba" (CPU) or "torch"; None picks numba on CPU. Both give identical output.

    Returns:
        Canonical ``Groups``.

    Example:
        >>> t, one = torch.tensor, torch.ones(1)
        >>> a = make_groups(t([0, 1, 2, 3, 4]), t([0] * 5), one, t([0]), t([1]))
        >>> b = make_groups(t([2, 3, 4, 5, 6]), t([0] * 5), one * 2, t([1]), t([3]))
        >>> m = merge_frame_pair(a, b)  # OR = 3 / 5 = 0.6 > 0.3
        >>> m.point_idx.tolist(), m.votes.tolist(), m.best_frame.tolist()
        ([0, 1, 2, 3, 4, 5, 6], [1, 1, 2, 2, 2, 1, 1], [1])
    """
    threshold = check_merge_args(rule, threshold)
    if rule == "none" or a.num_groups == 0 or b.num_groups == 0:
        return concat_groups([a, b])
    if a.point_idx.device != b.point_idx.device:
        raise InputError(
            f"groups to merge must share a device; got {a.point_idx.device} and {b.point_idx.device}"
        )
    ptr_a, ptr_b = _group_ptr(a.group_idx, a.num_groups), _group_ptr(b.group_idx, b.num_groups)
    size_a, size_b = ptr_a[1:] - ptr_a[:-1], ptr_b[1:] - ptr_b[:-1]  # (G_a,), (G_b,)
    ov = _overlaps(a, b, ptr_a, backend)
    ratio = overlap_ratio(ov.count, size_a[ov.a_idx], size_b[ov.b_idx], rule)
    cand = ratio > threshold if rule == "ovmap" else ratio >= threshold
    match = greedy_match(ov.a_idx[cand], ov.b_idx[cand], ratio[cand])

    device = a.point_idx.device
    matched_a = torch.zeros(a.num_groups, dtype=torch.bool, device=device)
    matched_b = torch.zeros(b.num_groups, dtype=torch.bool, device=device)
    matched_a[match.a_idx] = True
    matched_b[match.b_idx] = True
    rest_a = (~matched_a).nonzero().squeeze(1)
    rest_b = (~matched_b).nonzero().squeeze(1)
    none_a = torch.full_like(rest_b, -1)
    none_b = torch.full_like(rest_a, -1)
    src_a = torch.cat([match.a_idx, rest_a, none_a])  # (G',) a group of each output, -1 none
    src_b = torch.cat([match.b_idx, none_b, rest_b])  # (G',)

    # Metadata: the higher-scored side wins (a on ties).
    sa = torch.where(src_a >= 0, a.score[src_a.clamp_min(0)], float("-inf"))
    sb = torch.where(src_b >= 0, b.score[src_b.clamp_min(0)], float("-inf"))
    from_a = sa >= sb
    pick_a, pick_b = src_a.clamp_min(0), src_b.clamp_min(0)
    score = torch.where(from_a, sa, sb).to(torch.float32)
    best_frame = torch.where(from_a, a.best_frame[pick_a], b.best_frame[pick_b])
    best_label = torch.where(from_a, a.best_label[pick_a], b.best_label[pick_b])

    # Entries: union of the two sides' point lists, votes added on shared points.
    shared = torch.zeros(src_a.shape[0], dtype=torch.int64, device=device)
    if match.a_idx.numel():
        # |a_i ∩ b_j| of each matched pair, looked up in the (sorted) overlap list.
        key = ov.a_idx * max(b.num_groups, 1) + ov.b_idx
        pos = torch.searchsorted(key, match.a_idx * max(b.num_groups, 1) + match.b_idx)
        shared[: match.a_idx.numel()] = ov.count[pos]
    out_size = (
        torch.where(src_a >= 0, size_a[pick_a], 0)
        + torch.where(src_b >= 0, size_b[pick_b], 0)
        - shared
    )  # (G',)
    if _use_numba(backend, device):
        out_ptr = torch.zeros(src_a.shape[0] + 1, dtype=torch.int64)
        torch.cumsum(out_size, 0, out=out_ptr[1:])
        pts, grp, vot = _union_numba(
            _np(ptr_a),
            _np(a.point_idx),
            _np(a.votes),
            _np(ptr_b),
            _np(b.point_idx),
            _np(b.votes),
            _np(src_a),
            _np(src_b),
            _np(out_ptr),
        )
        return Groups(
            torch.from_numpy(pts),
            torch.from_numpy(grp),
            torch.from_numpy(vot),
            score,
            best_frame,
            best_label,
        )
    new_of_a = torch.empty(a.num_groups, dtype=torch.int64, device=device)
    new_of_b = torch.empty(b.num_groups, dtype=torch.int64, device=device)
    out_ids = torch.arange(src_a.shape[0], device=device)
    new_of_a[src_a[src_a >= 0]] = out_ids[src_a >= 0]
    new_of_b[src_b[src_b >= 0]] = out_ids[src_b >= 0]
    point, group, votes = _fold(
        torch.cat([a.point_idx, b.point_idx]),
        torch.cat([new_of_a[a.group_idx], new_of_b[b.group_idx]]),
        torch.cat([a.votes, b.votes]),
    )
    return Groups(point, group, votes, score, best_frame, best_label)


def merge_tree(
    frames: Sequence[Groups],
    threshold: float | None = None,
    rule: str = "ovmap",
    backend: str | None = None,
) -> Groups:
    """The paper's hierarchical merge: frames merged pairwise (2t, 2t+1) level by level.

    At level l, node j covers frames [j·2^l, (j+1)·2^l); an odd last node passes through to the
    next level unchanged. ``rule="none"`` concatenates every frame's groups.

    Args:
        frames: T >= 1 canonical ``Groups``, one per frame, in frame order (empty ones allowed).
        threshold: see ``merge_frame_pair``.
        rule: "ovmap", "sam3d" or "none".
        backend: see ``merge_frame_pair``.

    Returns:
        Canonical ``Groups`` of the whole scene.

    Example:
        >>> t, one = torch.tensor, torch.ones(1)
        >>> f = [make_groups(t([0, 1, 2]), t([0, 0, 0]), one * s, t([s]), t([1])) for s in range(3)]
        >>> g = merge_tree(f)
        >>> g.num_groups, g.votes.tolist(), g.best_frame.tolist()
        (1, [3, 3, 3], [2])
    """
    threshold = check_merge_args(rule, threshold)
    if len(frames) == 0:
        raise InputError("merge_tree needs at least one frame's groups; got none")
    for i, f in enumerate(frames):
        check_groups(f, f"frames[{i}]")
    if rule == "none":
        return concat_groups(list(frames))
    nodes = list(frames)
    while len(nodes) > 1:
        nxt = [
            merge_frame_pair(nodes[i], nodes[i + 1], threshold, rule, backend)
            for i in range(0, len(nodes) - 1, 2)
        ]
        if len(nodes) % 2:
            nxt.append(nodes[-1])
        nodes = nxt
    return nodes[0]


class TreeMerger:
    """Streaming ``merge_tree``: push one frame's groups at a time, hold only O(log T) nodes.

    The stack holds complete nodes of strictly decreasing level (a binary counter of the frames
    pushed): a new level-0 node merges with the top while their levels agree. ``finish``
    reproduces ``merge_tree``'s pairing exactly for any T: at level l, ``merge_tree``'s last
    node [⌊T/2^l⌋·2^l, T) is partial when T mod 2^l ≠ 0; it merges (as the right side) with the
    full node before it exactly when bit l of T is set — that full node is the stack's level-l
    node — and otherwise passes up. So the flush walks the stack from the lowest level up,
    carrying the partial node and merging ``(stack node, carry)`` at each stack entry.

    Args:
        threshold: see ``merge_frame_pair``.
        rule: "ovmap", "sam3d" or "none".
        backend: see ``merge_frame_pair``.

    Example:
        >>> t, one = torch.tensor, torch.ones(1)
        >>> m = TreeMerger()
        >>> for s in range(3):
        ...     m.push(make_groups(t([0, 1, 2]), t([0, 0, 0]), one * s, t([s]), t([1])))
        >>> m.finish().votes.tolist()
        [3, 3, 3]
    """

    def __init__(
        self, threshold: float | None = None, rule: str = "ovmap", backend: str | None = None
    ):
        self.threshold = check_merge_args(rule, threshold)
        self.rule = rule
        self.backend = backend
        self.num_frames = 0
        self._stack: list[tuple[int, Groups]] = []

    def _merge(self, left: Groups, right: Groups) -> Groups:
        return merge_frame_pair(left, right, self.threshold, self.rule, self.backend)

    @property
    def num_nodes(self) -> int:
        """Partial nodes held now (<= log2(T) + 1)."""
        return len(self._stack)

    def push(self, groups: Groups) -> None:
        """Adds the next frame's canonical groups (frames in order, empty groups allowed)."""
        check_groups(groups, f"frame {self.num_frames}")
        node, level = groups, 0
        while self._stack and self._stack[-1][0] == level:
            _, left = self._stack.pop()
            node = self._merge(left, node)
            level += 1
        self._stack.append((level, node))
        self.num_frames += 1

    def current(self) -> Groups:
        """``merge_tree`` of the frames pushed so far, leaving the stream open (an online map)."""
        if not self._stack:
            raise InputError("TreeMerger: no frame was pushed")
        carry = None
        for _, node in reversed(self._stack):  # lowest level first
            carry = node if carry is None else self._merge(node, carry)
        return carry

    def finish(self) -> Groups:
        """Merges what is held into the scene's groups (same as ``merge_tree``) and resets."""
        out = self.current()
        self._stack = []
        self.num_frames = 0
        return out


def check_merge_args(rule: str, threshold: float | None) -> float:
    """Validates a merge rule and threshold; returns the threshold (the rule's default if None).

    Example:
        >>> check_merge_args("sam3d", None)
        0.5
    """
    if rule not in RULES:
        raise InputError(f"merge rule must be one of {'|'.join(RULES)}; got {rule!r}")
    if threshold is None:
        return DEFAULT_THRESHOLD[rule]
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
        raise InputError(f"merge threshold must be a number in (0, 1]; got {threshold!r}")
    if not 0.0 < float(threshold) <= 1.0:
        raise InputError(f"merge threshold must be in (0, 1]; got {threshold}")
    return float(threshold)


def refine_voxel(groups: Groups, points: Tensor, voxel_size: float) -> Groups:
    """Re-expresses groups at voxel resolution, so votes count per voxel (the paper's refinement).

    P is cut into cubic voxels of ``voxel_size`` (the paper: a quarter of the lift voxel). For
    every group and every voxel it touches, all points of P in that voxel join the group, each
    carrying the group's total votes in that voxel. So a voxel's vote weight in the dominant
    voting is (votes in the voxel) × (points in the voxel): a group that covers one point of a
    well-seen voxel still owns the whole voxel, and group dominance is decided voxel by voxel.
    We chose to spread the voxel total to every point (rather than keep one vote per voxel) so
    that superpoints that cut through a voxel still see all of its votes.

    With P at 2–3 cm spacing and a 0.75 cm voxel, a voxel almost never holds two points, and
    this is (nearly) the identity.

    Args:
        groups: canonical groups on P.
        points: (N, 3) float scene cloud P, metres.
        voxel_size: voxel edge in metres, > 0.

    Returns:
        Canonical ``Groups`` (same groups and metadata, new entries).

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.5, 0, 0]])
        >>> g = make_groups(torch.tensor([0, 2]), torch.tensor([0, 0]), torch.ones(1),
        ...                 torch.tensor([0]), torch.tensor([1]), votes=torch.tensor([3, 1]))
        >>> r = refine_voxel(g, pts, 0.1)
        >>> r.point_idx.tolist(), r.votes.tolist()
        ([0, 1, 2], [3, 3, 1])
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if not voxel_size > 0:
        raise InputError(f"refine voxel_size must be > 0 metres; got {voxel_size}")
    if groups.num_entries == 0:
        return groups
    cell = torch.floor(points.to(torch.float64) / voxel_size).long()  # (N, 3)
    _, voxel = torch.unique(cell, dim=0, return_inverse=True)  # (N,) in 0..V-1
    num_voxels = int(voxel.max()) + 1
    by_voxel = torch.argsort(voxel, stable=True)  # points grouped by voxel, in index order
    vptr = torch.zeros(num_voxels + 1, dtype=torch.int64, device=points.device)
    torch.cumsum(scatter_count(voxel, num_voxels), 0, out=vptr[1:])

    key = groups.group_idx * num_voxels + voxel[groups.point_idx]  # (E,)
    uniq, inv = torch.unique(key, return_inverse=True)  # (U,) touched (group, voxel) pairs
    total = scatter_sum(groups.votes, inv, uniq.shape[0])  # (U,)
    ug, uv = uniq // num_voxels, uniq % num_voxels
    n_in = vptr[uv + 1] - vptr[uv]  # (U,) points in each touched voxel
    rep = torch.repeat_interleave(torch.arange(uniq.shape[0], device=key.device), n_in)
    start = torch.cumsum(n_in, 0) - n_in
    slot = torch.arange(rep.shape[0], device=key.device) - start[rep] + vptr[uv][rep]
    point, group, votes = _fold(by_voxel[slot], ug[rep], total[rep])
    return groups._replace(point_idx=point, group_idx=group, votes=votes)


# ----------------------------------------------------------------------------- internals


def _np(x: Tensor) -> np.ndarray:
    return x.contiguous().numpy()


def _use_numba(backend: str | None, device: torch.device) -> bool:
    if backend is None:
        return device.type == "cpu"
    if backend not in ("numba", "torch"):
        raise InputError(f"merge backend must be numba or torch; got {backend!r}")
    if backend == "numba" and device.type != "cpu":
        raise InputError(f"backend='numba' needs CPU tensors; got {device}")
    return backend == "numba"


def _group_ptr(group_idx: Tensor, num_groups: int) -> Tensor:
    """(G+1,) CSR offsets of canonical entries: group g's entries are ptr[g]:ptr[g+1]."""
    bounds = torch.arange(num_groups + 1, device=group_idx.device)
    return torch.searchsorted(group_idx, bounds)  # entries are sorted by group


def _fold(point: Tensor, group: Tensor, votes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sorts entries by (group, point) and sums the votes of repeated pairs."""
    if point.numel() == 0:
        return point, group, votes
    n = int(point.max()) + 1
    key, inv = torch.unique(group * n + point, return_inverse=True)  # (E',) sorted
    return key % n, key // n, scatter_sum(votes, inv, key.shape[0])


def _overlap_torch(a: Groups, b: Groups) -> Overlaps:
    device = a.point_idx.device
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    if a.num_entries == 0 or b.num_entries == 0:
        return Overlaps(empty, empty, empty)
    order = torch.argsort(b.point_idx, stable=True)
    bp, bg = b.point_idx[order], b.group_idx[order]  # (E_b,) b entries by point
    lo = torch.searchsorted(bp, a.point_idx)
    hi = torch.searchsorted(bp, a.point_idx, right=True)
    n_hit = hi - lo  # (E_a,) b entries on each a entry's point
    rep = torch.repeat_interleave(torch.arange(a.num_entries, device=device), n_hit)
    start = torch.cumsum(n_hit, 0) - n_hit
    pos = lo[rep] + torch.arange(rep.shape[0], device=device) - start[rep]
    num_b = max(b.num_groups, 1)
    key, cnt = torch.unique(a.group_idx[rep] * num_b + bg[pos], return_counts=True)
    return Overlaps(key // num_b, key % num_b, cnt)


@numba.njit(cache=True)
def _overlap_numba(ptr_a, pts_a, pts_b, grp_b, num_b):  # pragma: no cover - jit
    # point -> b groups (CSR by counting sort; within a point, b entries keep their order)
    num_points = 0
    for e in range(pts_b.shape[0]):
        num_points = max(num_points, pts_b[e] + 1)
    head = np.zeros(num_points + 1, np.int64)
    for e in range(pts_b.shape[0]):
        head[pts_b[e] + 1] += 1
    for p in range(num_points):
        head[p + 1] += head[p]
    fill = head[:-1].copy()
    b_at = np.empty(pts_b.shape[0], np.int64)
    for e in range(pts_b.shape[0]):
        p = pts_b[e]
        b_at[fill[p]] = grp_b[e]
        fill[p] += 1
    num_a = ptr_a.shape[0] - 1
    acc = np.zeros(max(num_b, 1), np.int64)
    touched = np.empty(max(num_b, 1), np.int64)
    cap = 64 + 4 * (num_a + num_b)
    out_a = np.empty(cap, np.int64)
    out_b = np.empty(cap, np.int64)
    out_c = np.empty(cap, np.int64)
    n = 0
    for i in range(num_a):  # one sparse row of A·Bᵀ at a time
        nt = 0
        for e in range(ptr_a[i], ptr_a[i + 1]):
            p = pts_a[e]
            if p >= num_points:
                continue
            for q in range(head[p], head[p + 1]):
                h = b_at[q]
                if acc[h] == 0:
                    touched[nt] = h
                    nt += 1
                acc[h] += 1
        if nt == 0:
            continue
        row = np.sort(touched[:nt])
        if n + nt > cap:
            cap = 2 * (n + nt)
            out_a = _grow(out_a, n, cap)
            out_b = _grow(out_b, n, cap)
            out_c = _grow(out_c, n, cap)
        for h in row:
            out_a[n] = i
            out_b[n] = h
            out_c[n] = acc[h]
            acc[h] = 0
            n += 1
    return out_a[:n].copy(), out_b[:n].copy(), out_c[:n].copy()


@numba.njit(cache=True)
def _grow(x, n, cap):  # pragma: no cover - jit
    y = np.empty(cap, x.dtype)
    y[:n] = x[:n]
    return y


@numba.njit(cache=True)
def _union_numba(
    ptr_a, pts_a, vot_a, ptr_b, pts_b, vot_b, src_a, src_b, out_ptr
):  # pragma: no cover - jit
    # Each output group: a two-pointer merge of its (sorted) a run and b run.
    total = out_ptr[-1]
    pts = np.empty(total, np.int64)
    grp = np.empty(total, np.int64)
    vot = np.empty(total, np.int64)
    for k in range(src_a.shape[0]):
        o = out_ptr[k]
        grp[o : out_ptr[k + 1]] = k
        i, j = src_a[k], src_b[k]
        ea = ea_end = eb = eb_end = 0
        if i >= 0:
            ea, ea_end = ptr_a[i], ptr_a[i + 1]
        if j >= 0:
            eb, eb_end = ptr_b[j], ptr_b[j + 1]
        while ea < ea_end and eb < eb_end:
            pa, pb = pts_a[ea], pts_b[eb]
            if pa < pb:
                pts[o] = pa
                vot[o] = vot_a[ea]
                ea += 1
            elif pb < pa:
                pts[o] = pb
                vot[o] = vot_b[eb]
                eb += 1
            else:
                pts[o] = pa
                vot[o] = vot_a[ea] + vot_b[eb]
                ea += 1
                eb += 1
            o += 1
        while ea < ea_end:
            pts[o] = pts_a[ea]
            vot[o] = vot_a[ea]
            ea += 1
            o += 1
        while eb < eb_end:
            pts[o] = pts_b[eb]
            vot[o] = vot_b[eb]
            eb += 1
            o += 1
    return pts, grp, vot
