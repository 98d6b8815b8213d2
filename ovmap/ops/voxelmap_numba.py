"""The CPU kernels of ``VoxelCloud.integrate``: a frame's samples binned into voxels in one pass.

The same arithmetic as the tensor ops of ``ovmap.ops.voxelmap`` (each multiply, add, divide and
square root in the same order, none fused), so both give the cloud the same bits: every strided
depth pixel is unprojected, keyed and binned as it is read, its sums going straight into its
voxel's row of the frame (rows in order of first sight, each summed in pixel order as the tensor
path's ``index_add_`` sums them). Voxels are found through open-addressing hash tables of the
voxel keys (linear probing, at most half full, each key beside its value): one per frame, and
the cloud's own, which replaces the tensor path's sorted key array and its re-sort on every
frame that adds points.
Fresh voxels take their ids in rising key order, as the tensor path gives them.
"""

from __future__ import annotations

import numba
import numpy as np

EMPTY = -1  # an empty slot (keys are >= 0)
BITS = 21
OFFSET = 1 << (BITS - 1)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _slot(key, mask):
    """The home slot of ``key`` (splitmix64's finaliser: neighbouring voxels spread out)."""
    x = np.uint64(key)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return np.int64(x & np.uint64(mask))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def find_slot(table, key):
    """The slot of ``table`` (rows of (key, value), a power of two many, never full) holding
    ``key``, or the empty slot where it would go."""
    mask = table.shape[0] - 1
    s = _slot(key, mask)
    while table[s, 0] != key and table[s, 0] != EMPTY:
        s = (s + 1) & mask
    return s


def empty_table(capacity: int) -> np.ndarray:
    """(capacity, 2) int64 rows of (key, value), every key EMPTY: a key and its value share a
    cache line, so a probe costs one miss."""
    table = np.empty((capacity, 2), np.int64)
    table[:, 0] = EMPTY
    return table


@numba.njit(cache=True, nogil=True, error_model="numpy")
def rehash(table, capacity):
    """A table of ``capacity`` slots holding the entries of ``table``."""
    new = np.empty((capacity, 2), np.int64)
    new[:, 0] = EMPTY
    for s in range(table.shape[0]):
        if table[s, 0] != EMPTY:
            t = find_slot(new, table[s, 0])
            new[t, 0] = table[s, 0]
            new[t, 1] = table[s, 1]
    return new


def scratch(h: int, w: int, stride: int) -> tuple:
    """The work arrays ``bin_frame`` fills for frames of (h, w) at ``stride``: its hash table
    of (key, row) (empty, twice the samples), the slot of each row, and a row per sample.
    Kept between frames: fresh pages for them every frame cost more than the binning."""
    cap = ((h + stride - 1) // stride) * ((w + stride - 1) // stride)
    size = 1
    while size < 2 * cap:
        size *= 2
    return (
        empty_table(size),
        np.empty(cap, np.int64),  # slot of each row
        np.empty(cap, np.int64),  # key
        np.empty(cap, np.int64),  # count
        np.empty(cap, np.float64),  # weight sum
        np.empty((cap, 3), np.float64),  # weighted position sum
        np.empty((cap, 3), np.float64),  # view direction sum
        np.empty((cap, 3), np.float64),  # colour sum
        np.empty(cap, np.bool_),  # some sample unexplained
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clear(table, slot, m):
    for r in range(m):
        table[slot[r], 0] = EMPTY


@numba.njit(cache=True, nogil=True, error_model="numpy")
def bin_frame(
    depth,  # (H, W) float depth, metres
    known,  # (H, W) float rendered depth of the cloud ((1, 1) when unused)
    use_known,  # bool
    stride,
    max_depth,
    surface_tol,
    fx,
    fy,
    cx,
    cy,  # float64 depth intrinsics
    R,  # (3, 3) float64 camera-to-world rotation
    t,  # (3,) float64 camera centre
    voxel,
    rgb,  # (Hc, Wc, 3) uint8 colour ((1, 1, 3) when unused)
    use_rgb,  # bool
    fxc,
    fyc,
    cxc,
    cyc,  # float64 colour intrinsics
    table,
    slot,
    keys,
    count,
    wsum,
    sums,
    view,
    colour,
    unexplained,  # the arrays of ``scratch(H, W, stride)``
):
    """Bins one frame's valid samples into voxels, rows in order of first sight.

    Returns:
        (m, status): the first m rows of ``keys``, ``count``, ``wsum``, ``sums``, ``view``,
        ``colour`` and ``unexplained`` are the frame's voxels; status 0, or 1 when a sample
        lies too far from the origin for a key (nothing else is then valid). The table is
        left empty again.
    """
    h, w = depth.shape
    hc, wc = rgb.shape[0], rgb.shape[1]
    lo, hi = -float(OFFSET), float(OFFSET)
    m = 0
    last_key, last_row = EMPTY, 0
    col = np.empty(w, np.float64)  # (u - cx) / fx of each column: the same value, computed once
    for x in range(0, w, stride):
        col[x] = (float(x) - cx) / fx
    for y in range(0, h, stride):
        row = (float(y) - cy) / fy
        for x in range(0, w, stride):
            z = np.float64(depth[y, x])
            if not (z > 0 and z <= max_depth and np.isfinite(z)):
                continue
            explained = False
            if use_known:
                kd = np.float64(known[y, x])
                explained = kd > 0 and abs(z - kd) <= surface_tol
            c0 = col[x] * z
            c1 = row * z
            w0 = c0 * R[0, 0] + c1 * R[0, 1] + z * R[0, 2] + t[0]
            w1 = c0 * R[1, 0] + c1 * R[1, 1] + z * R[1, 2] + t[1]
            w2 = c0 * R[2, 0] + c1 * R[2, 1] + z * R[2, 2] + t[2]
            f0, f1, f2 = np.floor(w0 / voxel), np.floor(w1 / voxel), np.floor(w2 / voxel)
            if not (lo <= f0 < hi and lo <= f1 < hi and lo <= f2 < hi):
                _clear(table, slot, m)
                return 0, 1
            key = (
                ((np.int64(f0) + OFFSET) << (2 * BITS))
                | ((np.int64(f1) + OFFSET) << BITS)
                | (np.int64(f2) + OFFSET)
            )
            if key != last_key:  # neighbouring pixels mostly share a voxel: skip the probe
                s = find_slot(table, key)
                if table[s, 0] == EMPTY:
                    table[s, 0] = key
                    table[s, 1] = m
                    slot[m] = s
                    keys[m] = key
                    count[m] = 0
                    wsum[m] = 0.0
                    unexplained[m] = False
                    for j in range(3):
                        sums[m, j] = 0.0
                        view[m, j] = 0.0
                        colour[m, j] = 0.0
                    m += 1
                last_key, last_row = key, table[s, 1]
            r = last_row
            inv = 1.0 / max(z, 0.1)
            inv2 = inv * inv
            weight = inv2 * inv2
            count[r] += 1
            wsum[r] += weight
            sums[r, 0] += w0 * weight
            sums[r, 1] += w1 * weight
            sums[r, 2] += w2 * weight
            d0, d1, d2 = t[0] - w0, t[1] - w1, t[2] - w2
            norm = max(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-12)
            view[r, 0] += d0 / norm
            view[r, 1] += d1 / norm
            view[r, 2] += d2 / norm
            if use_rgb:
                uc = min(max(np.int64(np.rint(c0 / z * fxc + cxc)), 0), wc - 1)
                vc = min(max(np.int64(np.rint(c1 / z * fyc + cyc)), 0), hc - 1)
                for j in range(3):
                    colour[r, j] += np.float64(rgb[vc, uc, j])
            if not explained:
                unexplained[r] = True
    _clear(table, slot, m)
    return m, 0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def look_up(table, keys, unexplained, m, ids):
    """Fills ``ids[:m]`` with each frame voxel's point (-1: not in the cloud's ``table``) and
    returns the rows of the voxels to make: not in the cloud and with a sample its surface does
    not explain."""
    fresh = np.empty(m, np.int64)
    n = 0
    for r in range(m):
        s = find_slot(table, keys[r])
        if table[s, 0] == EMPTY:
            ids[r] = -1
            if unexplained[r]:
                fresh[n] = r
                n += 1
        else:
            ids[r] = table[s, 1]
    return fresh[:n]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def insert(table, keys, ids):
    """Enters ``keys`` (none in ``table`` yet) with their points ``ids``."""
    for r in range(keys.shape[0]):
        s = find_slot(table, keys[r])
        table[s, 0] = keys[r]
        table[s, 1] = ids[r]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def add_frame(ids, m, count, wsum, sums, view, colour, g_count, g_wsum, g_sum, g_view, g_rgb):
    """Adds each kept frame voxel's sums (``ids[r] >= 0``) to its point's."""
    for r in range(m):
        i = ids[r]
        if i < 0:
            continue
        g_count[i] += count[r]
        g_wsum[i] += wsum[r]
        for j in range(3):
            g_sum[i, j] += sums[r, j]
            g_view[i, j] += view[r, j]
            g_rgb[i, j] += colour[r, j]
