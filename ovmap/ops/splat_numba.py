"""The CPU kernel of ``render_point_depth``: one frame's splat, closing and plane depth in numba.

The same algorithm as the torch path of ``ovmap.ops.render`` (its module docstring): square
splats with power-of-two radii, the nearest point winning each pixel, drawn as a cascade of
2-tap min passes from the largest radius down; the optional closing as the same cascade with
max; the optional tangent-plane depth of each pixel's winner. What differs is the layout: one
frame is one call that walks its points once and the image a few times in place, where the
torch path runs about a hundred whole-image tensor ops a frame; and a radius level with few
splats (near points) is drawn directly, window by window, instead of by passes over the whole
padded image. A min (or max) over windows gives the same image whichever way each window is
drawn, so both choices are exact. Frames of a batch run in parallel threads (``nogil``), one
buffer set per frame, so the result does not depend on the thread count.

Keys: a pixel keeps the smallest ``(float32 bits of z) << 32 | entry``, where entries are the
frame's drawn points in rising point index. Positive float32s order like their bit patterns, so
this is the torch path's rank order (nearest point first, the lower point index on equal
depths) without sorting, and the winning entry is the key's low half.

Points are projected in float64 (as the naive reference loop of the tests), the torch path in
float32: a point within a float32 rounding of a pixel boundary can land one pixel over, so the
two agree on all but a few pixels in ten thousand (``tests/ops/test_render.py``); depths are
float32 in both.
"""

from __future__ import annotations

import numba
import numpy as np

EMPTY = np.iinfo(np.int64).max  # the key of "no point" (larger than every key)
_LOW = 0xFFFFFFFF


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _level_code(r: int) -> int:
    """0 for radius 0, else 1 + log2(r) (r a power of two)."""
    code = 0
    while r > 0:
        r >>= 1
        code += 1
    return code


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fold(row, src, t, n, take_max):
    """``row[x] = op(row[x], src[x])`` for x < n, through the scratch ``t`` (src may overlap row)."""
    for x in range(n):
        t[x] = src[x]
    if take_max:
        for x in range(n):
            row[x] = max(row[x], t[x])
    else:
        for x in range(n):
            row[x] = min(row[x], t[x])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pass(buf, hc, wc, a, tmp, take_max, box):
    """``x[i] = op(x[i], x[i + a])`` along W, then along H, in place on ``buf[:hc, :wc]``.

    Only ``box`` = [y0, y1, x0, x1] (half-open) is visited: everything outside it holds the
    neutral value, so the pass leaves it as it is. The box then grows by ``a`` towards the
    origin (values move from i + a to i) and is clipped to the shrunk buffer. ``tmp`` is a
    scratch row: reading the shifted values from it lets LLVM vectorize.
    """
    y0, y1 = box[0], min(box[1], hc)
    x0, x1 = max(box[2] - a, 0), min(box[3], wc - a)  # the columns that can change
    n = max(x1 - x0, 0)
    t = tmp[:n]  # rows are sliced so that loops start at 0: numba then skips negative-index
    for y in range(y0, y1):  # wraparound and LLVM vectorizes
        _fold(buf[y, x0:x1], buf[y, x0 + a : x1 + a], t, n, take_max)
    for y in range(max(y0 - a, 0), min(y1, hc - a)):
        _fold(buf[y, x0:x1], buf[y + a, x0:x1], t, n, take_max)
    box[0] = max(y0 - a, 0)
    box[1] = min(box[1], hc - a)
    box[2] = x0
    box[3] = x1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _plan(levels, nlev):
    """(nlev, 64) pass offsets run after inserting each level (ascending), wide ones first,
    -1 padded: ``ovmap.ops.render._pass_plan`` for the cascade's levels."""
    plan = np.full((max(nlev, 1), 64), -1, np.int64)
    total = 0
    for li in range(nlev):
        r2 = 2 * levels[li]
        k = 0
        while total < r2:
            step = min(r2 - total, total + 1)
            plan[li, k] = step
            total += step
            k += 1
        plan[li, :k] = plan[li, :k][::-1].copy()
    return plan


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _present_levels(counts):
    """The radius levels with a nonzero count among the 16 level codes (``_level_code``),
    ascending: (levels, their counts, their codes, how many), the arrays 16 long."""
    levels = np.empty(16, np.int64)
    count = np.empty(16, np.int64)
    codes = np.empty(16, np.int64)
    k = 0
    for c in range(16):
        if counts[c] > 0:
            levels[k] = 0 if c == 0 else 1 << (c - 1)
            count[k] = counts[c]
            codes[k] = c
            k += 1
    return levels, count, codes, k


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cascade_levels(levels, counts, nlev, h, w):
    """How many of the ascending ``levels`` the pass cascade draws; the rest (the largest) are
    drawn window by window. A level goes direct when its ``counts`` windows cost fewer pixel
    visits than the passes it needs (two per offset over the padded image)."""
    keep = nlev
    while keep > 1:
        top, below = levels[keep - 1], levels[keep - 2]
        offsets = 0
        total, goal = 2 * below, 2 * top
        while total < goal:
            total += min(goal - total, total + 1)
            offsets += 1
        passes = 2 * offsets * (h + 2 * top) * (w + 2 * top)
        if counts[keep - 1] * (2 * top + 1) * (2 * top + 1) >= passes:
            break
        keep -= 1
    return keep


@numba.njit(cache=True, nogil=True, error_model="numpy")
def splat_frame(
    points,  # (N, 3) float32 world points
    R,  # (3, 3) float64 camera-to-world rotation
    t,  # (3,) float64 camera centre, world coordinates
    fx,
    fy,
    cx,
    cy,  # float64 intrinsics
    h,
    w,
    radius,  # float32 splat radius, metres (0 = none)
    radius_px,  # int minimum radius in pixels
    max_radius_px,  # int cap
    near,  # float32
    close,  # bool
    cull,  # bool: back-face culling (normals given)
    plane,  # bool: tangent-plane depth (normals given)
    normals,  # (N, 3) float32 world normals ((1, 3) when unused)
    far,  # float32 metres the plane depth may go beyond the winner's depth (radius_px = 0)
    nearer,  # float32 metres it may come in front of it (radius_px = 0)
    depth_out,  # (H, W) float32, written
    index_out,  # (H, W) int64, written
):
    """Renders one frame into ``depth_out`` and ``index_out`` (see the module docstring)."""
    n = points.shape[0]
    f32 = np.float32
    m = max(max_radius_px, radius_px) + 1.0
    # 1. the points that reach the image: camera coordinates (float64, as the naive reference
    # loop), pixel, radius level and key, packed in rising point order
    point = np.empty(n, np.int64)
    pu = np.empty(n, np.int64)
    pv = np.empty(n, np.int64)
    rad = np.empty(n, np.int64)
    key = np.empty(n, np.int64)
    code = np.empty(n, np.int8)
    cam = np.empty((n, 3), np.float32)  # camera coordinates of the drawn points, by entry
    zs = np.empty(1, np.float32)
    zbits = zs.view(np.int32)
    counts = np.zeros(16, np.int64)
    k = 0
    for i in range(n):
        dx, dy, dz = points[i, 0] - t[0], points[i, 1] - t[1], points[i, 2] - t[2]
        z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        zs[0] = z
        z32 = zs[0]
        if not z32 > near:
            continue
        x = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        y = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        uf, vf = fx * x / z + cx, fy * y / z + cy
        if not (uf > -m and uf < w - 1 + m and vf > -m and vf < h - 1 + m):
            continue
        u, v = np.rint(uf), np.rint(vf)
        r_px = fx * radius / z if radius > 0 else 0.0
        if radius_px > 0 and r_px < radius_px:
            r_px = float(radius_px)
        r = 0
        ri = int(np.floor(min(r_px, float(max_radius_px)))) if r_px >= 1 else 0
        if ri >= 1:
            r = 1
            while r * 2 <= ri:
                r *= 2
        if not (u >= -r and u <= w - 1 + r and v >= -r and v <= h - 1 + r):
            continue
        if cull:  # the point must face the camera
            if not (-dx * normals[i, 0] - dy * normals[i, 1] - dz * normals[i, 2]) > 0:
                continue
        point[k], pu[k], pv[k], rad[k] = i, int(u), int(v), r
        cam[k, 0], cam[k, 1], cam[k, 2] = x, y, z32
        key[k] = (np.int64(zbits[0]) << 32) | k  # k rises with i: the order of (z, i)
        code[k] = _level_code(r)
        counts[code[k]] += 1
        k += 1
    e = k
    if e == 0:
        depth_out[:, :] = 0.0
        index_out[:, :] = -1
        return
    levels, lcount, _, nlev = _present_levels(counts)
    # 2. the min splat: cascade levels by passes, the largest (few) levels window by window
    ncas = _cascade_levels(levels, lcount, nlev, h, w)
    ncas_splat = ncas
    pad = 2 * levels[ncas - 1]
    plan = _plan(levels, ncas)
    buf = np.full((h + pad, w + pad), EMPTY, np.int64)
    tmp = np.empty(w + pad, np.int64)
    hc, wc = h + pad, w + pad
    box = np.array([hc, 0, wc, 0], np.int64)  # where values other than EMPTY are (none yet)
    for li in range(ncas - 1, -1, -1):
        lvl = levels[li]
        y0, y1, x0, x1 = box[0], box[1], box[2], box[3]
        for j in range(e):
            if rad[j] == lvl:
                y, x = pv[j] + lvl, pu[j] + lvl
                y0, y1, x0, x1 = min(y0, y), max(y1, y + 1), min(x0, x), max(x1, x + 1)
                if key[j] < buf[y, x]:
                    buf[y, x] = key[j]
        box[0], box[1], box[2], box[3] = y0, y1, x0, x1
        for p in range(plan.shape[1]):
            a = plan[li, p]
            if a < 0:
                break
            _pass(buf, hc, wc, a, tmp, False, box)
            hc -= a
            wc -= a
    ranks = buf[:h, :w].copy()
    for j in range(e):  # the direct levels
        r = rad[j]
        if r <= levels[ncas - 1]:
            continue
        for y in range(max(pv[j] - r, 0), min(pv[j] + r + 1, h)):
            row = ranks[y]
            for x in range(max(pu[j] - r, 0), min(pu[j] + r + 1, w)):
                row[x] = min(row[x], key[j])
    # 3. the closing: every covered pixel pushes its key over its winner's radius (max)
    if close and levels[nlev - 1] > 0:
        # each pixel's winner level code (-1 = none), with a count and bounding box per code
        lev = np.empty((h, w), np.int8)
        pcount = np.zeros(16, np.int64)
        bb = np.empty((16, 4), np.int64)  # rows [y0, y1), columns [x0, x1)
        bb[:, 0], bb[:, 1], bb[:, 2], bb[:, 3] = h, 0, w, 0
        for y in range(h):
            row, lrow = ranks[y], lev[y]
            for x in range(w):
                kk = row[x]
                c = -1
                if kk != EMPTY:
                    c = code[kk & _LOW]
                    pcount[c] += 1
                    if x < bb[c, 2]:
                        bb[c, 2] = x
                    if x >= bb[c, 3]:
                        bb[c, 3] = x + 1
                    if y < bb[c, 0]:
                        bb[c, 0] = y
                    bb[c, 1] = y + 1
                lrow[x] = c
        clev, ccount, ccode, nc = _present_levels(pcount)
        ncas = _cascade_levels(clev, ccount, nc, h, w)
        top = clev[ncas - 1]
        pad = 2 * top
        plan = _plan(clev, ncas)
        if pad == 2 * levels[ncas_splat - 1]:  # the splat's buffer has this shape: reuse it
            cbuf = buf
            cbuf[:, :] = -1
        else:
            cbuf = np.full((h + pad, w + pad), -1, np.int64)
            tmp = np.empty(w + pad, np.int64)
        hc, wc = h + pad, w + pad
        box = np.array([hc, 0, wc, 0], np.int64)  # where values other than -1 are
        for li in range(ncas - 1, -1, -1):
            lvl, c = clev[li], ccode[li]
            if lvl > 0:
                y0, y1, x0, x1 = bb[c, 0], bb[c, 1], bb[c, 2], bb[c, 3]
                box[0] = min(box[0], y0 + lvl)
                box[1] = max(box[1], y1 + lvl)
                box[2] = min(box[2], x0 + lvl)
                box[3] = max(box[3], x1 + lvl)
                n_ = x1 - x0
                cc = np.int8(c)
                for y in range(y0, y1):  # sliced rows: 0-based loops vectorize
                    dst = cbuf[y + lvl, x0 + lvl : x1 + lvl]
                    src, lv = ranks[y, x0:x1], lev[y, x0:x1]
                    for x in range(n_):
                        dst[x] = max(dst[x], src[x] if lv[x] == cc else -1)
            for p in range(plan.shape[1]):
                a = plan[li, p]
                if a < 0:
                    break
                _pass(cbuf, hc, wc, a, tmp, True, box)
                hc -= a
                wc -= a
        closed = cbuf[:h, :w]
        for li in range(ncas, nc):  # the direct levels
            r, c = clev[li], ccode[li]
            for y in range(bb[c, 0], bb[c, 1]):
                for x in range(bb[c, 2], bb[c, 3]):
                    if lev[y, x] != c:
                        continue
                    kk = ranks[y, x]
                    for yy in range(max(y - r, 0), min(y + r + 1, h)):
                        row = closed[yy]
                        for xx in range(max(x - r, 0), min(x + r + 1, w)):
                            row[xx] = max(row[xx], kk)
        for y in range(h):
            row, crow = ranks[y], closed[y]
            for x in range(w):
                row[x] = max(row[x], crow[x])
    # 4. outputs: the winner's point and depth, or where its tangent plane meets the ray
    table = np.zeros((e, 4), np.float32)  # per entry: z, and 1/depth = a·u + b·v + c
    for j in range(e):
        i = point[j]
        x, y, z = cam[j, 0], cam[j, 1], cam[j, 2]
        table[j, 0] = z
        if plane:
            nx = normals[i, 0] * R[0, 0] + normals[i, 1] * R[1, 0] + normals[i, 2] * R[2, 0]
            ny = normals[i, 0] * R[0, 1] + normals[i, 1] * R[1, 1] + normals[i, 2] * R[2, 1]
            nz = normals[i, 0] * R[0, 2] + normals[i, 1] * R[1, 2] + normals[i, 2] * R[2, 2]
            offset = nx * x + ny * y + nz * z
            if abs(offset) < 1e-9:
                table[j, 3] = 1.0 / z
            else:
                inv = 1.0 / offset
                a_ = nx * inv / fx
                b_ = ny * inv / fy
                table[j, 1] = a_
                table[j, 2] = b_
                table[j, 3] = nz * inv - a_ * cx - b_ * cy
    sixth = f32(6.0)
    for y in range(h):
        fy_ = f32(y)
        for x in range(w):
            kk = ranks[y, x]
            if kk == EMPTY:
                depth_out[y, x] = 0.0
                index_out[y, x] = -1
                continue
            j = kk & _LOW
            index_out[y, x] = point[j]
            d = table[j, 0]
            if plane:
                hi, lo = far, nearer
                if radius_px > 0:
                    reach = max(f32(radius_px * d / fx), radius)
                    hi, lo = (reach, reach / sixth) if not close else (reach / sixth, reach)
                zp = f32(1.0) / (table[j, 3] + table[j, 1] * f32(x) + table[j, 2] * fy_)
                if zp > 0:
                    d = min(max(zp, d - lo), d + hi)
            depth_out[y, x] = d
