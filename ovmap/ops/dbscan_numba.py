"""The CPU kernel of ``ovmap.ops.postprocess.split_disconnected``: DBSCAN inside every instance
at once on a voxel grid of cell size ``eps``, in numba.

The same clustering as the k-d-tree path (its docstring): core points have at least
``min_samples`` same-instance points within ``eps`` (themselves included), core points within
``eps`` of each other join one cluster (union-find), a non-core point joins the cluster of its
nearest core point within ``eps`` (ties: the lowest index), the rest is noise. The neighbours of
a point lie in the 27 grid cells around its own, so no pair list is built: the k-d-tree path
materialises every pair (~2.5 million for a 100k-point room at eps = 10 cm) and its graph.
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
def _d2(xyz, i, j):
    """Squared distance of points i and j, summed in the order x, y, z."""
    dx, dy, dz = xyz[i, 0] - xyz[j, 0], xyz[i, 1] - xyz[j, 1], xyz[i, 2] - xyz[j, 2]
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, nogil=True, error_model="numpy")
def dbscan_pieces(xyz, inst, eps, min_samples):
    """(n,) int64 piece of every point, -1 = noise; a piece is a DBSCAN cluster and is
    numbered by its lowest core point (the representative of its union-find set).

    Args:
        xyz: (n, 3) float64 points.
        inst: (n,) int64 instance rank of each point (0..I-1); only same-instance points are
            neighbours.
        eps: neighbourhood radius (a neighbour at distance exactly ``eps`` counts).
        min_samples: neighbours (the point itself included) that make a core point.
    """
    n = xyz.shape[0]
    lo = np.empty(3)
    for a in range(3):
        lo[a] = xyz[:, a].min()
    cell = np.empty((n, 3), np.int64)
    dims = np.zeros(3, np.int64)
    for i in range(n):
        for a in range(3):
            c = int(np.floor((xyz[i, a] - lo[a]) / eps))
            cell[i, a] = c
            dims[a] = max(dims[a], c + 3)
    keys = np.empty(n, np.int64)  # (instance, cell) with a margin of one cell on each side
    for i in range(n):
        keys[i] = (
            ((inst[i] * dims[0] + cell[i, 0] + 1) * dims[1] + cell[i, 1] + 1) * dims[2]
            + cell[i, 2]
            + 1
        )
    order = np.argsort(keys, kind="mergesort")  # points grouped by cell, ascending inside one
    sk = keys[order]
    # the cells present: their keys and the range of ``order`` each covers
    starts = np.empty(n + 1, np.int64)
    ckeys = np.empty(n, np.int64)
    nc = 0
    for q in range(n):
        if q == 0 or sk[q] != sk[q - 1]:
            ckeys[nc] = sk[q]
            starts[nc] = q
            nc += 1
    starts[nc] = n
    ckeys = ckeys[:nc]
    # the (up to 27) cells around each present cell
    nbr = np.full((nc, 27), -1, np.int64)
    for c in range(nc):
        k = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    target = ckeys[c] + (dx * dims[1] + dy) * dims[2] + dz
                    j = np.searchsorted(ckeys, target)
                    if j < nc and ckeys[j] == target:
                        nbr[c, k] = j
                        k += 1
    cell_of = np.empty(n, np.int64)  # the present-cell index of every point
    for c in range(nc):
        for q in range(starts[c], starts[c + 1]):
            cell_of[order[q]] = c
    eps2 = eps * eps
    # 1. core points: neighbours within eps, the point itself included (counted until
    # min_samples: only whether it is reached matters)
    core = np.zeros(n, np.bool_)
    for i in range(n):
        c = cell_of[i]
        found = 0
        for k in range(27):
            cc = nbr[c, k]
            if cc < 0 or found >= min_samples:
                break
            for q in range(starts[cc], starts[cc + 1]):
                if _d2(xyz, i, order[q]) <= eps2:
                    found += 1
                    if found >= min_samples:
                        break
        core[i] = found >= min_samples
    # 2. clusters: union-find over core-core neighbour pairs; the root is the lowest index
    parent = np.arange(n)
    for i in range(n):
        if not core[i]:
            continue
        c = cell_of[i]
        for k in range(27):
            cc = nbr[c, k]
            if cc < 0:
                break
            for q in range(starts[cc], starts[cc + 1]):
                j = order[q]
                if j <= i or not core[j]:
                    continue
                if _d2(xyz, i, j) <= eps2:
                    a, b = _find(parent, i), _find(parent, j)
                    if a < b:
                        parent[b] = a
                    elif b < a:
                        parent[a] = b
    label = np.full(n, -1, np.int64)
    for i in range(n):
        if core[i]:
            label[i] = _find(parent, i)
    # 3. border points: the cluster of the nearest core point within eps (ties: lowest index)
    for i in range(n):
        if core[i]:
            continue
        best, best_d = -1, np.inf
        c = cell_of[i]
        for k in range(27):
            cc = nbr[c, k]
            if cc < 0:
                break
            for q in range(starts[cc], starts[cc + 1]):
                j = order[q]
                if not core[j]:
                    continue
                d2 = _d2(xyz, i, j)
                if d2 <= eps2:
                    d = np.sqrt(d2)
                    if d < best_d or (d == best_d and j < best):
                        best, best_d = j, d
        if best >= 0:
            label[i] = label[best]
    return label
