"""The CPU kernel of ``ovmap.ops.postprocess.split_disconnected``: DBSCAN inside every instance
at once on voxel grids, in numba.

The same clustering as the k-d-tree path (its docstring): core points have at least
``min_samples`` same-instance points within ``eps`` (themselves included), core points within
``eps`` of each other join one cluster (union-find), a non-core point joins the cluster of its
nearest core point within ``eps`` (ties: the lowest index), the rest is noise. No pair list is
built (the k-d-tree path materialises every pair, ~2.5 million for a 100k-point room at
eps = 10 cm, and its graph):

* core points and border points scan the 27 cells around their own on a grid of cell ``eps``
  (the core count stops at ``min_samples``);
* clusters are joined pair by pair on that grid, or, where its cells are dense (``DENSE``),
  on a grid of cell ``eps / 2``, where two points of one cell are within ``eps`` of each other
  (the cell's diagonal is 0.87 ``eps``): a cell's core points are one cluster at once, and two
  cells (of the 125 within reach) are compared only while their clusters are apart, until one
  pair joins them. A dense surface's cells are mostly joined by their first pair, where the
  pair-by-pair scan visits every pair. Both give the same sets.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _find(parent, i):
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        parent[i], i = root, parent[i]
    return root


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _union(parent, i, j):
    """Join the sets of i and j; the root stays the lowest index of the set."""
    a, b = _find(parent, i), _find(parent, j)
    if a < b:
        parent[b] = a
    elif b < a:
        parent[a] = b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _d2(xyz, i, j):
    """Squared distance of points i and j, summed in the order x, y, z."""
    dx, dy, dz = xyz[i, 0] - xyz[j, 0], xyz[i, 1] - xyz[j, 1], xyz[i, 2] - xyz[j, 2]
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, nogil=True, error_model="numpy")
def cell_grid(xyz, inst, size, reach):
    """The (instance, cell) grid of cell ``size`` with a margin of ``reach`` cells each side:
    ``order`` (points grouped by cell, ascending inside one), ``starts`` (the range of
    ``order`` each present cell covers), the present cells' sorted keys, the per-point cell,
    the key steps to the ``(2 reach + 1)³`` cells around a cell (itself first), and the grid's
    origin ``lo`` and ``dims``: a point at p is in cell ``floor((p − lo) / size)`` per axis, whose
    key (instance 0) is ``((c0 + reach) · dims1 + c1 + reach) · dims2 + c2 + reach``."""
    n = xyz.shape[0]
    lo = np.empty(3)
    for a in range(3):
        lo[a] = xyz[:, a].min()
    cell = np.empty((n, 3), np.int64)
    dims = np.zeros(3, np.int64)
    for i in range(n):
        for a in range(3):
            c = int(np.floor((xyz[i, a] - lo[a]) / size))
            cell[i, a] = c
            dims[a] = max(dims[a], c + 1 + 2 * reach)
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = (
            ((inst[i] * dims[0] + cell[i, 0] + reach) * dims[1] + cell[i, 1] + reach) * dims[2]
            + cell[i, 2]
            + reach
        )
    order = np.argsort(keys, kind="mergesort")
    sk = keys[order]
    starts = np.empty(n + 1, np.int64)
    ckeys = np.empty(n, np.int64)
    nc = 0
    for q in range(n):
        if q == 0 or sk[q] != sk[q - 1]:
            ckeys[nc] = sk[q]
            starts[nc] = q
            nc += 1
    starts[nc] = n
    cell_of = np.empty(n, np.int64)  # the present-cell index of every point
    for c in range(nc):
        for q in range(starts[c], starts[c + 1]):
            cell_of[order[q]] = c
    width = 2 * reach + 1
    offsets = np.empty(width**3, np.int64)
    offsets[0] = 0
    k = 1
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dz in range(-reach, reach + 1):
                if dx != 0 or dy != 0 or dz != 0:
                    offsets[k] = (dx * dims[1] + dy) * dims[2] + dz
                    k += 1
    return order, starts[: nc + 1], ckeys[:nc].copy(), cell_of, offsets, lo, dims


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _around(ckeys, offsets):
    """(C, K) the present cells around each present cell (-1 padded at the end)."""
    nc = ckeys.shape[0]
    nbr = np.full((nc, offsets.shape[0]), -1, np.int64)
    for c in range(nc):
        k = 0
        for o in range(offsets.shape[0]):
            target = ckeys[c] + offsets[o]
            j = np.searchsorted(ckeys, target)
            if j < nc and ckeys[j] == target:
                nbr[c, k] = j
                k += 1
    return nbr


DENSE = 16
"""Points an ``eps`` cell holds on average above which clusters are joined cell by cell on the
half-``eps`` grid (a grown mesh's 230k vertices: 27 a cell, 3× faster) rather than pair by pair
(a room's 100k vertices: 9 a cell, 2× faster so)."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _join_pairs(xyz, eps, core, parent, order, starts, cell_of, nbr):
    """Union every core-core pair within ``eps``, each point against the 27 cells around it."""
    eps2 = eps * eps
    for i in range(xyz.shape[0]):
        if not core[i]:
            continue
        c = cell_of[i]
        for k in range(nbr.shape[1]):
            cc = nbr[c, k]
            if cc < 0:
                break
            for q in range(starts[cc], starts[cc + 1]):
                j = order[q]
                if j <= i or not core[j]:
                    continue
                if _d2(xyz, i, j) <= eps2:
                    _union(parent, i, j)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _join_cells(xyz, inst, eps, core, parent):
    """The same sets as ``_join_pairs`` on the half-``eps`` grid of the core points: one cell's
    core points joined at once, two cells compared only while apart, until a pair joins them."""
    fine = np.nonzero(core)[0]  # the core points, ascending
    if fine.shape[0] == 0:
        return
    eps2 = eps * eps
    forder, fstarts, fkeys, _, foffsets, _, _ = cell_grid(xyz[fine], inst[fine], eps / 2, 2)
    nf = fkeys.shape[0]
    for c in range(nf):
        for q in range(fstarts[c] + 1, fstarts[c + 1]):
            _union(parent, fine[forder[fstarts[c]]], fine[forder[q]])
    for c in range(nf):
        first = fine[forder[fstarts[c]]]
        for k in range(1, foffsets.shape[0]):
            if foffsets[k] < 0:  # each pair of cells once
                continue
            target = fkeys[c] + foffsets[k]
            cc = np.searchsorted(fkeys, target)
            if cc >= nf or fkeys[cc] != target:
                continue
            if _find(parent, first) == _find(parent, fine[forder[fstarts[cc]]]):
                continue
            joined = False
            for q in range(fstarts[c], fstarts[c + 1]):
                i = fine[forder[q]]
                for w in range(fstarts[cc], fstarts[cc + 1]):
                    j = fine[forder[w]]
                    if _d2(xyz, i, j) <= eps2:
                        _union(parent, i, j)
                        joined = True
                        break
                if joined:
                    break


@numba.njit(cache=True, nogil=True, error_model="numpy")
def dbscan_pieces(xyz, inst, eps, min_samples, border_first=False):
    """(n,) int64 piece of every point, -1 = noise; a piece is a DBSCAN cluster and is
    numbered by its lowest core point (the representative of its union-find set).

    Args:
        xyz: (n, 3) float64 points.
        inst: (n,) int64 instance rank of each point (0..I-1); only same-instance points are
            neighbours.
        eps: neighbourhood radius (a neighbour at distance exactly ``eps`` counts).
        min_samples: neighbours (the point itself included) that make a core point.
        border_first: a border point joins the cluster of the lowest number among the core
            points within ``eps`` (open3d's ``cluster_dbscan``, which grows clusters one at a
            time from the lowest unvisited core point, so a border point keeps the first that
            reaches it) rather than the nearest core point's.
    """
    n = xyz.shape[0]
    eps2 = eps * eps
    order, starts, ckeys, cell_of, offsets, _, _ = cell_grid(xyz, inst, eps, 1)
    nbr = _around(ckeys, offsets)
    # 1. core points: neighbours within eps, the point itself included (counted until
    # min_samples: only whether it is reached matters)
    core = np.zeros(n, np.bool_)
    for i in range(n):
        c = cell_of[i]
        found = 0
        for k in range(nbr.shape[1]):
            cc = nbr[c, k]
            if cc < 0 or found >= min_samples:
                break
            for q in range(starts[cc], starts[cc + 1]):
                if _d2(xyz, i, order[q]) <= eps2:
                    found += 1
                    if found >= min_samples:
                        break
        core[i] = found >= min_samples
    # 2. clusters: union-find over core-core pairs within eps; the root is the lowest index
    parent = np.arange(n)
    if n >= DENSE * starts.shape[0]:  # on average DENSE points or more an eps cell
        _join_cells(xyz, inst, eps, core, parent)
    else:
        _join_pairs(xyz, eps, core, parent, order, starts, cell_of, nbr)
    label = np.full(n, -1, np.int64)
    for i in range(n):
        if core[i]:
            label[i] = _find(parent, i)
    # 3. border points: the cluster of the nearest core point within eps (ties: lowest index),
    # or with border_first the lowest-numbered cluster within eps
    for i in range(n):
        if core[i]:
            continue
        best, best_d = -1, np.inf
        c = cell_of[i]
        for k in range(nbr.shape[1]):
            cc = nbr[c, k]
            if cc < 0:
                break
            for q in range(starts[cc], starts[cc + 1]):
                j = order[q]
                if not core[j]:
                    continue
                d2 = _d2(xyz, i, j)
                if d2 <= eps2:
                    d = label[j] if border_first else np.sqrt(d2)
                    if d < best_d or (d == best_d and j < best):
                        best, best_d = j, d
        if best >= 0:
            label[i] = label[best]
    return label
