"""Overlap counting between two sets of groups, and the overlap ratios of the merge rules.

The CPU path joins the two sides' entries on their points in a numba kernel, linear in the
entries, the point range and the shared-point pairs (no sort); on any other device (or with
``backend="torch"``) a sort-based torch path gives identical results (a test keeps them equal).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numba
import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import Groups, group_offsets
from ovmap.utils.params import choices

OverlapRatio = Literal["ovmap", "min_ratio", "iou"]
RATIOS = choices(OverlapRatio)
"""Overlap ratios: the paper's |a∩b| / max (eq. 2), SAM3D's |a∩b| / min, and IoU (the released
code's ``overlap_criterion`` lo / so / iou)."""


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
        >>> from ovmap.ops.groups import make_groups
        >>> a = make_groups(torch.tensor([0, 1, 2, 3]), torch.tensor([0, 0, 1, 1]), torch.ones(2), torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.long))
        >>> b = make_groups(torch.tensor([1, 2, 3]), torch.tensor([0, 0, 0]), torch.ones(1), torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.long))
        >>> ov = overlap_counts(a, b)
        >>> ov.a_idx.tolist(), ov.b_idx.tolist(), ov.count.tolist()
        ([0, 1], [0, 0], [1, 2])
    """
    return overlaps_with_offsets(a, b, group_offsets(a.group_idx, a.num_groups), backend)


def overlaps_with_offsets(a: Groups, b: Groups, ptr_a: Tensor, backend: str | None) -> Overlaps:
    """``overlap_counts`` given a's CSR offsets (``group_offsets``), which callers often hold."""
    if use_numba(backend, a.point_idx.device):
        ia, ib, cnt = _overlap_numba(
            as_numpy(ptr_a),
            as_numpy(a.point_idx),
            as_numpy(b.point_idx),
            as_numpy(b.group_idx),
            b.num_groups,
        )
        return Overlaps(torch.from_numpy(ia), torch.from_numpy(ib), torch.from_numpy(cnt))
    return _overlap_torch(a, b)


def overlap_ratio(count: Tensor, size_a: Tensor, size_b: Tensor, rule: str = "ovmap") -> Tensor:
    """Overlap ratio of group pairs, float64 (exact ties: equal fractions give equal doubles).

    ``ovmap``: |a∩b| / max(|a|, |b|), the paper's OR (eq. 2; the released code's ``lo``): a
    small mask inside a big one scores low. ``min_ratio``: |a∩b| / min(|a|, |b|), SAM3D's ratio
    (the released code's ``so``): a small mask inside a big one scores 1. ``iou``:
    |a∩b| / |a∪b| (the released code's ``iou``).

    Args:
        count: (P,) int64 |a_i ∩ b_j| of each pair.
        size_a: (P,) int64 |a_i| (unique points).
        size_b: (P,) int64 |b_j|.
        rule: one of ``RATIOS``.

    Example:
        >>> c, sa, sb = torch.tensor([3]), torch.tensor([3]), torch.tensor([12])
        >>> [overlap_ratio(c, sa, sb, r).item() for r in ("ovmap", "min_ratio", "iou")]
        [0.25, 1.0, 0.25]
    """
    if rule == "ovmap":
        denom = torch.maximum(size_a, size_b)
    elif rule == "min_ratio":
        denom = torch.minimum(size_a, size_b)
    elif rule == "iou":
        denom = size_a + size_b - count
    else:
        raise InputError(f"overlap ratio must be one of {'|'.join(RATIOS)}; got {rule!r}")
    return count.to(torch.float64) / denom.to(torch.float64)


def as_numpy(x: Tensor) -> np.ndarray:
    """A contiguous CPU tensor's numpy view (for the numba kernels)."""
    return x.contiguous().numpy()


def use_numba(backend: str | None, device: torch.device) -> bool:
    """Whether the numba kernels run: ``backend`` None picks them on the CPU, torch elsewhere."""
    if backend is None:
        return device.type == "cpu"
    if backend not in ("numba", "torch"):
        raise InputError(f"merge backend must be numba or torch; got {backend!r}")
    if backend == "numba" and device.type != "cpu":
        raise InputError(f"backend='numba' needs CPU tensors; got {device}")
    return backend == "numba"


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
