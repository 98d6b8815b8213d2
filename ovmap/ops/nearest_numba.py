"""The nearest reference point of every query point within a radius, on a dense voxel grid of
cell ``radius``, in numba: what scipy's ``cKDTree.query(k=1, distance_upper_bound=radius)``
returns (float64 distances; a tie goes to the lowest reference index, where the tree's pick
depends on its build), with no tree: the candidates of a query lie in the 27 cells around its
own, and a cell's reference points are one contiguous run found by the cell's key. The grid is
dense (one int64 a cell over the references' box), so it is used up to ``MAX_CELLS`` cells (a
room at a few centimetres) and the tree beyond. 5× faster than the tree on the grown mesh's
carry (230k vertices onto 140k cloud points within 4.5 cm, one thread).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError

MAX_CELLS = 1 << 25
"""The most cells of the dense grid (256 MB of run starts); beyond, scipy's tree is used."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nearest_grid(ref, query, radius, lo, dims):
    n, m = ref.shape[0], query.shape[0]
    num = dims[0] * dims[1] * dims[2]
    key = np.empty(n, np.int64)
    for i in range(n):
        k = 0
        for a in range(3):
            k = k * dims[a] + int(np.floor((ref[i, a] - lo[a]) / radius))
        key[i] = k
    starts = np.zeros(num + 1, np.int64)  # a counting sort: cell k's points are
    for i in range(n):  # sref[starts[k]:starts[k + 1]], ascending index inside one
        starts[key[i] + 1] += 1
    for k in range(num):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    sref = np.empty((n, 3))
    sidx = np.empty(n, np.int64)
    for i in range(n):
        w = fill[key[i]]
        fill[key[i]] += 1
        sidx[w] = i
        for a in range(3):
            sref[w, a] = ref[i, a]
    dist = np.full(m, np.inf)
    index = np.full(m, -1, np.int64)
    r2 = radius * radius
    for i in range(m):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        cx = int(np.floor((qx - lo[0]) / radius))
        cy = int(np.floor((qy - lo[1]) / radius))
        cz = int(np.floor((qz - lo[2]) / radius))
        best, best_d2 = -1, np.inf
        for x in range(max(cx - 1, 0), min(cx + 2, dims[0])):
            for y in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for z in range(max(cz - 1, 0), min(cz + 2, dims[2])):
                    k = (x * dims[1] + y) * dims[2] + z
                    for w in range(starts[k], starts[k + 1]):
                        ex, ey, ez = qx - sref[w, 0], qy - sref[w, 1], qz - sref[w, 2]
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 < best_d2 or (d2 == best_d2 and sidx[w] < best):
                            best, best_d2 = sidx[w], d2
        if best >= 0 and best_d2 <= r2:
            index[i] = best
            dist[i] = np.sqrt(best_d2)
    return dist, index


def nearest_within(ref: Tensor, query: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """The nearest of the (N, 3) ``ref`` points to each of the (M, 3) ``query`` points, within
    ``radius`` metres (a point at exactly ``radius`` counts), in float64.

    Returns:
        (M,) float64 distances (inf where none is within ``radius``) and (M,) int64 indices
        into ``ref`` (-1 there), on the CPU.

    Raises:
        InputError: ``radius`` not finite and > 0, points not (N, 3) or not finite.

    Example:
        >>> ref = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
        >>> d, i = nearest_within(ref, torch.tensor([[0.9, 0, 0], [5.0, 0, 0]]), 0.5)
        >>> i.tolist(), round(d[0].item(), 3)
        ([1, -1], 0.1)
    """
    if not (isinstance(radius, int | float) and np.isfinite(radius) and radius > 0):
        raise InputError(f"nearest_within: radius must be finite and > 0 metres; got {radius}")
    arrays = []
    for name, x in (("ref", ref), ("query", query)):
        if x.ndim != 2 or x.shape[1] != 3:
            raise InputError(f"nearest_within: {name} must be (N, 3); got {tuple(x.shape)}")
        a = np.ascontiguousarray(x.detach().cpu().to(torch.float64).numpy())
        if not np.isfinite(a).all():
            raise InputError(f"nearest_within: {name} has non-finite coordinates")
        arrays.append(a)
    r, q = arrays
    m = q.shape[0]
    if r.shape[0] == 0 or m == 0:
        return torch.full((m,), float("inf"), dtype=torch.float64), torch.full((m,), -1)
    lo = r.min(0)
    dims = np.floor((r.max(0) - lo) / radius).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) > MAX_CELLS:
        from scipy.spatial import cKDTree

        tree = cKDTree(r, balanced_tree=False, compact_nodes=False)
        dist, index = tree.query(q, k=1, distance_upper_bound=radius)
        far = ~(dist <= radius)
        index[far], dist[far] = -1, np.inf
        return torch.from_numpy(dist), torch.from_numpy(index.astype(np.int64))
    dist, index = _nearest_grid(r, q, float(radius), lo, dims)
    return torch.from_numpy(dist), torch.from_numpy(index)
