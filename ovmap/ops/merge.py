"""The paper's merge (Sec. III-B): frame pairs (2t, 2t+1) merged level by level, matched groups
joined with their votes kept.

Groups (``ovmap.ops.groups``) are merged by counting their overlaps (``ovmap.ops.overlap``),
matching candidate pairs one to one (``ovmap.ops.matching``) and joining each matched pair's
point lists. The CPU path takes the union of matched groups in a numba kernel; on any other
device (or with ``backend="torch"``) a sort-based torch path gives identical results.
SAM3D's own merge, which works on per-frame point clouds instead, is ``ovmap.ops.sam3d``.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numba
import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import (
    BestView,
    Groups,
    check_groups,
    concat_groups,
    fold_entries,
    group_offsets,
    groups_nbytes,
    make_groups,  # noqa: F401 - the doctests use it
)
from ovmap.ops.matching import greedy_match
from ovmap.ops.overlap import (
    OverlapRatio,
    as_numpy,
    overlap_ratio,
    overlaps_with_offsets,
    use_numba,
)
from ovmap.ops.scatter import scatter_count, scatter_sum
from ovmap.ops.tree import PairwiseTree
from ovmap.utils.params import Range, check, choices

MergeRule = Literal[OverlapRatio, "none"]
RULES = choices(MergeRule)
"""Merge rules: an overlap ratio (``ovmap.ops.overlap.RATIOS``) or no merging."""

DEFAULT_THRESHOLD = {"ovmap": 0.3, "min_ratio": 0.5, "iou": 0.3, "none": 0.3}
"""Threshold of each rule when none is given (the released OV-MAP evaluation uses 0.3)."""

Compare = Literal["gt", "ge"]
COMPARES = choices(Compare)
"""How a ratio passes the threshold: ``gt`` = ratio > t (the paper's eq. 3), ``ge`` = ratio >= t
(the released code; SAM3D)."""

MergeThreshold = Annotated[float, Range(gt=0, le=1)]
"""An overlap threshold: in (0, 1]."""


def merge_frame_pair(
    a: Groups,
    b: Groups,
    threshold: float | None = None,
    rule: str = "ovmap",
    backend: str | None = None,
    compare: str = "gt",
) -> Groups:
    """Merges two nodes of the merge tree (frames 2t and 2t+1, or two merged spans).

    Candidate pairs: those whose overlap ratio passes the threshold — ``ovmap``:
    |a∩b| / max(|a|, |b|) (the paper's OR, eq. 2); ``min_ratio``: |a∩b| / min(|a|, |b|)
    (SAM3D's ratio, on OV-MAP's one-to-one matching — not SAM3D's algorithm, which is
    ``ovmap.ops.sam3d``); ``iou``. ``compare="gt"`` keeps ratio > threshold (the paper's eq. 3),
    ``"ge"`` ratio >= threshold (the released code). Candidates are matched one-to-one
    greedily in descending ratio (ties: lower a index, then lower b index; see
    ``greedy_match``). A matched pair becomes one group: the union of the points with votes
    added (the reference concatenates the point lists keeping duplicates) and the better
    ``BestView`` of the two (higher score, a on a tie). Unmatched groups pass through.

    Output groups, like the reference: matched pairs in acceptance order, then a's unmatched
    groups in order, then b's. ``rule="none"`` concatenates a and b.

    Args:
        a: canonical groups of the earlier node.
        b: canonical groups of the later node (same device).
        threshold: in (0, 1]; None = the rule's default (``DEFAULT_THRESHOLD``).
        rule: one of ``RULES``.
        backend: "numba" (CPU) or "torch"; None picks numba on CPU. Both give identical output.
        compare: "gt" or "ge" (``COMPARES``).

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
    threshold = check_merge_args(rule, threshold, compare)
    if rule == "none" or a.num_groups == 0 or b.num_groups == 0:
        return concat_groups([a, b])
    if a.point_idx.device != b.point_idx.device:
        raise InputError(
            f"groups to merge must share a device; got {a.point_idx.device} and {b.point_idx.device}"
        )
    ptr_a, ptr_b = (
        group_offsets(a.group_idx, a.num_groups),
        group_offsets(b.group_idx, b.num_groups),
    )
    size_a, size_b = ptr_a[1:] - ptr_a[:-1], ptr_b[1:] - ptr_b[:-1]  # (G_a,), (G_b,)
    ov = overlaps_with_offsets(a, b, ptr_a, backend)
    ratio = overlap_ratio(ov.count, size_a[ov.a_idx], size_b[ov.b_idx], rule)
    cand = ratio > threshold if compare == "gt" else ratio >= threshold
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

    # Best view: the higher-scored side's record (a on ties); a missing side scores -inf.
    # Support (masks, 2D confidences): the two sides added.
    pick_a, pick_b = src_a.clamp_min(0), src_b.clamp_min(0)
    best = BestView.merged(a.best.take(pick_a), b.best.take(pick_b), src_a >= 0, src_b >= 0)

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
    if use_numba(backend, device):
        out_ptr = torch.zeros(src_a.shape[0] + 1, dtype=torch.int64)
        torch.cumsum(out_size, 0, out=out_ptr[1:])
        pts, grp, vot = _union_numba(
            as_numpy(ptr_a),
            as_numpy(a.point_idx),
            as_numpy(a.votes),
            as_numpy(ptr_b),
            as_numpy(b.point_idx),
            as_numpy(b.votes),
            as_numpy(src_a),
            as_numpy(src_b),
            as_numpy(out_ptr),
        )
        return Groups(torch.from_numpy(pts), torch.from_numpy(grp), torch.from_numpy(vot), best)
    new_of_a = torch.empty(a.num_groups, dtype=torch.int64, device=device)
    new_of_b = torch.empty(b.num_groups, dtype=torch.int64, device=device)
    out_ids = torch.arange(src_a.shape[0], device=device)
    new_of_a[src_a[src_a >= 0]] = out_ids[src_a >= 0]
    new_of_b[src_b[src_b >= 0]] = out_ids[src_b >= 0]
    point, group, votes = fold_entries(
        torch.cat([a.point_idx, b.point_idx]),
        torch.cat([new_of_a[a.group_idx], new_of_b[b.group_idx]]),
        torch.cat([a.votes, b.votes]),
    )
    return Groups(point, group, votes, best)


class TreeMerger:
    """The paper's hierarchical merge, streamed: frames' groups merged pairwise (2t, 2t+1)
    level by level (``ovmap.ops.tree.PairwiseTree``, which holds O(log T) nodes and proves the
    streaming pairing is the level-by-level one).

    Push one frame's groups at a time; ``current()`` is the merge of the frames so far,
    ``finish()`` the scene's. With ``rule="none"`` every frame's groups are kept side by side.

    Args:
        threshold, rule, backend, compare: see ``merge_frame_pair``.
        skip_empty: frames without groups are left out of the tree, so the pairing runs over
            the frames that have some (the released code drops a frame whose filtered cloud is
            empty before its tree); False = they are empty leaves and the pairing follows the
            frame order.

    Example:
        >>> t, one = torch.tensor, torch.ones(1)
        >>> m = TreeMerger()
        >>> for s in range(3):
        ...     m.push(make_groups(t([0, 1, 2]), t([0, 0, 0]), one * s, t([s]), t([1])))
        >>> g = m.finish()
        >>> g.num_groups, g.votes.tolist(), g.best_frame.tolist()
        (1, [3, 3, 3], [2])
    """

    def __init__(
        self,
        threshold: float | None = None,
        rule: str = "ovmap",
        backend: str | None = None,
        compare: str = "gt",
        skip_empty: bool = False,
    ):
        self.threshold = check_merge_args(rule, threshold, compare)
        self.rule = rule
        self.backend = backend
        self.compare = compare
        self.skip_empty = bool(skip_empty)
        self.num_frames = 0
        self._tree: PairwiseTree[Groups] = PairwiseTree(self._merge)
        self._skipped: Groups | None = None  # the answer when every frame was skipped

    def _merge(self, left: Groups, right: Groups) -> Groups:
        return merge_frame_pair(left, right, self.threshold, self.rule, self.backend, self.compare)

    @property
    def num_nodes(self) -> int:
        """Partial nodes held now (<= log2(T) + 1)."""
        return self._tree.num_nodes

    def push(self, groups: Groups) -> None:
        """Adds the next frame's canonical groups (frames in order, empty groups allowed)."""
        check_groups(groups, f"frame {self.num_frames}")
        self.num_frames += 1
        if self.skip_empty and groups.num_groups == 0:
            self._skipped = groups
            return
        self._tree.push(groups)

    def nbytes(self) -> int:
        """Bytes of the tensors the held nodes keep."""
        return groups_nbytes(self._tree.nodes())

    def best_frames(self) -> Tensor:
        """(B,) int64 frame indices of the best views of the groups held now (with repeats).

        Every group of ``current()`` (and of ``finish()``) takes its best view from one of
        these, so a frame outside them can no longer be any group's best view (live mapping
        drops its crops' source then)."""
        nodes = self._tree.nodes()
        if not nodes and self._skipped is not None:
            nodes = [self._skipped]
        if not nodes:
            return torch.zeros(0, dtype=torch.int64)
        return torch.cat([n.best.frame.long() for n in nodes])

    def current(self, superpoint: Tensor | None = None) -> Groups:
        """The merge of the frames pushed so far, leaving the stream open (an online map).

        ``superpoint`` is unread (the tree reads no superpoints; ``ConsensusMerger``'s
        interface, which can, is the same)."""
        if not self._tree.num_nodes:
            if self._skipped is not None:
                return self._skipped
            raise InputError("TreeMerger: no frame was pushed")
        return self._tree.fold()

    def finish(self, superpoint: Tensor | None = None) -> Groups:
        """Merges what is held into the scene's groups and resets (``superpoint`` unread, as
        ``current``'s)."""
        out = self.current()
        self._tree.clear()
        self._skipped = None
        self.num_frames = 0
        return out


def check_merge_args(rule: str, threshold: float | None, compare: str = "gt") -> float:
    """Validates a merge rule, threshold and comparison; returns the threshold (the rule's
    default if None).

    Example:
        >>> check_merge_args("min_ratio", None)
        0.5
    """
    if rule == "sam3d":
        raise InputError(
            "merge rule 'sam3d' is gone: SAM3D's ratio on OV-MAP's tree is rule=min_ratio "
            "(experiment=ovmap_with_sam3d_ratio); SAM3D as released is merge=sam3d with "
            "pipeline=sam3d (experiment=baseline_sam3d)"
        )
    check("merge.rule", MergeRule, rule)
    check("merge.compare", Compare, compare)
    if threshold is None:
        return DEFAULT_THRESHOLD[rule]
    return float(check("merge.threshold", MergeThreshold, threshold))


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
    point, group, votes = fold_entries(by_voxel[slot], ug[rep], total[rep])
    return groups._replace(point_idx=point, group_idx=group, votes=votes)


# ----------------------------------------------------------------------------- internals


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
