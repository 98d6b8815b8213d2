"""Z-buffer point splatting: depth, point-index and colour images of a cloud from B cameras.

How the splat is fast (``render_point_depth``): every point gets a square splat whose radius is
quantised *down* to a power of two (0, 1, 2, 4, 8, ...). The visible (frame, point) entries are
ranked by (depth, point index), and the z-buffer holds int32 ranks: the minimum rank is the
nearest point and, on equal depths, the lower point index, so depth and winner travel together
and ties are deterministic. A square min-window of radius r is separable and composes
(``window(a) ∘ window(b) = window(a + b)``), so the levels are drawn as one cascade from the
largest radius down: insert (scatter-min) the ranks of the largest level into a padded buffer,
run the 2-tap min passes ``x[i] = min(x[i], x[i + a])`` along W and H that widen everything
inserted so far, insert the next level, and so on. Power-of-two radii need only
``log2(r_max) + 2`` passes per axis in total, whatever the number of points, and the result is
exactly the naive loop over (2r+1)² offsets with the same quantised radii.

Splats large enough to close the gaps between points also overhang every silhouette by up to
their radius (a chair 0.5 m away grows by a point spacing into the wall behind it). The optional
``close`` step is a morphological closing: every covered pixel then pushes its own rank over its
own radius with a max-splat (the same cascade with max), so background pixels take back the
overhang while gaps inside a surface stay filled.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.splat_numba import splat_frame
from ovmap.utils.params import Backend, choices

_CHUNK_PIXELS = 640 * 480  # frames are splatted in chunks of about this many pixels
_NO_ROWS = np.zeros((1, 3), dtype=np.float32)  # the kernel's stand-in for absent normals/points

BACKENDS = choices(Backend)
"""Implementations of ``render_point_depth``: tensor ops (any device) or the numba CPU kernel."""


class PointRender(NamedTuple):
    """What a point splat leaves in each pixel.

    Attributes:
        depth: (B, H, W) float32 metres of the nearest splat, 0 = no point.
        point_idx: (B, H, W) int64 index of the point that won the pixel, -1 = none.
    """

    depth: Tensor
    point_idx: Tensor


def quantize_splat_radius(radius_px: Tensor, max_radius_px: int) -> Tensor:
    """Splat radii in pixels rounded down to a power of two: 0 below 1 px, else 2^⌊log2 r⌋.

    Args:
        radius_px: (*) float radii in pixels (>= 0).
        max_radius_px: cap applied before rounding (a cap that is no power of two rounds down).

    Returns:
        (*) int64 radii in {0, 1, 2, 4, 8, ...}.

    Example:
        >>> quantize_splat_radius(torch.tensor([0.7, 1.0, 3.9, 4.0, 100.0]), 16).tolist()
        [0, 1, 2, 4, 16]
    """
    r = torch.floor(torch.clamp(radius_px, min=0.0, max=float(max_radius_px)))
    _, exponent = torch.frexp(r)  # r = m · 2^e with m in [0.5, 1): largest power of two <= r
    pow2 = torch.ldexp(torch.ones_like(r), exponent - 1)
    return torch.where(r >= 1, pow2, torch.zeros_like(r)).long()


def _pass_plan(levels: list[int]) -> list[list[int]]:
    """Pass offsets to run after inserting each level (levels ascending, result aligned).

    A value inserted before passes with offsets ``a_1..a_k`` is spread over every subset sum of
    them; that set is the contiguous window ``[0, 2r]`` when, taken from the last pass back,
    each offset is at most one more than the sum of the passes after it. Greedy doubling within
    that rule gives ``[1, 1, 2, 4, ...]`` for powers of two.
    """
    plan, total = [], 0
    for r in levels:
        offsets = []
        while total < 2 * r:
            step = min(2 * r - total, total + 1)
            offsets.append(step)
            total += step
        plan.append(offsets[::-1])  # run the wide passes first
    return plan


def _world_to_camera(points: Tensor, cam_to_world: Tensor) -> Tensor:
    """(B, 3, N) camera coordinates of (N, 3) world points (rigid inverse, one GEMM a frame).

    Channels first, so x, y and z are each contiguous (B, N) rows. Frame by frame, so a frame's
    coordinates (and so its splat) do not depend on the batch it comes in: a GEMM's rounding
    depends on its shape.
    """
    Rt = cam_to_world[:, :3, :3].to(points.dtype).transpose(1, 2)  # (B, 3, 3) world → camera
    t = cam_to_world[:, :3, 3:].to(points.dtype)  # (B, 3, 1)
    shift = -(Rt @ t)  # (B, 3, 1)
    out = points.new_empty(cam_to_world.shape[0], 3, points.shape[0])
    for f in range(cam_to_world.shape[0]):
        torch.addmm(shift[f], Rt[f], points.T, out=out[f])
    return out


def _check_inputs(points: Tensor, K: Tensor, cam_to_world: Tensor, image_size) -> tuple:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if cam_to_world.ndim != 3 or cam_to_world.shape[1:] != (4, 4):
        raise InputError(f"cam_to_world must be (B, 4, 4); got {tuple(cam_to_world.shape)}")
    b = cam_to_world.shape[0]
    if K.ndim == 2:
        K = K.unsqueeze(0).expand(b, 3, 3)
    if K.shape != (b, 3, 3):
        raise InputError(f"K must be (3, 3) or (B, 3, 3) with B = {b}; got {tuple(K.shape)}")
    try:
        h, w = int(image_size[0]), int(image_size[1])
    except (TypeError, ValueError, IndexError):
        raise InputError(f"image_size must be (H, W); got {image_size!r}") from None
    if h <= 0 or w <= 0:
        raise InputError(f"image_size must be positive (H, W); got {image_size}")
    return K, b, h, w


def render_point_depth(
    points: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    image_size: tuple[int, int],
    radius: float = 0.0,
    radius_px: int = 0,
    max_radius_px: int = 8,
    near: float = 0.05,
    normals: Tensor | None = None,
    *,
    cull_back_faces: bool = True,
    close: bool = False,
    plane_depth: bool = False,
    backend: str = "auto",
) -> PointRender:
    """Renders a cloud as square splats into a z-buffer (scatter-min of depth per pixel).

    A point covers the pixels within Chebyshev distance ``r`` of its rounded projection, where
    ``r`` is the larger of ``radius_px`` and the projected world ``radius`` (``fx * radius / z``,
    so near points get larger splats), capped at ``max_radius_px`` and then **rounded down to a
    power of two** (0, 1, 2, 4, ...; see ``quantize_splat_radius``). Each pixel keeps the
    nearest covering point; equal depths go to the lower point index. Cost: one scatter per
    radius level plus ``log2(r_max) + 2`` min passes per image axis (module docstring); frames
    go through about one 640×480 frame's worth of pixels at a time, so the buffers stay in
    cache. ~6 ms a 640×480 frame of a 150k-point room on 2 CPU cores, ~10 ms with ``close`` and
    ``plane_depth`` (``benchmarks/bench_depth.py``).

    Args:
        points: (N, 3) world points, metres.
        K: (B, 3, 3) or (3, 3) intrinsics of the output images.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        image_size: (H, W) of the output.
        radius: splat radius in metres (world units).
        radius_px: minimum splat radius in pixels.
        max_radius_px: cap of the splat radius in pixels.
        near: points closer than this to the camera plane (metres, > 0) are not drawn.
        normals: (N, 3) optional point normals, used for back-face culling and ``plane_depth``.
        cull_back_faces: with ``normals``, points facing away from a camera are not drawn (so
            single-sided walls don't hide a room seen from outside); needs outward normals.
        close: morphological closing after the splat: each covered pixel pushes its winner
            over a square of the winner's radius and every pixel keeps the farthest winner it
            gets. Takes back the overhang of near splats over farther surfaces (radii fall with
            depth, so a farther surface never pushes into a nearer one's own points); costs
            about as much again as the splat.
        plane_depth: with ``normals``, a pixel's depth is where its ray meets the tangent plane
            of the winning point (an oriented splat instead of a screen-parallel one). Flat
            splats on slanted surfaces are biased: the nearest point of a window is drawn over
            farther surface (a floor seen 60° off its normal by up to ``r · tan 60°``), and the
            closing's farthest point the other way. The plane depth moves at most one splat
            radius, ``max(radius, radius_px · z / fx)`` metres, from the winner's own depth
            against that bias (beyond it without ``close``, in front of it with ``close``) and a
            sixth of that with it, so a plane seen edge-on cannot run off (on the synthetic
            benchmark one radius beats two or three: longer extrapolations past convex edges
            cost more than they gain on grazing floors). The normals' sign does not matter.
        backend: ``torch`` (tensor ops, any device), ``numba`` (the CPU kernel of
            ``ovmap.ops.splat_numba``, float32 CPU inputs only) or ``auto`` (numba for float32
            CPU inputs, else torch). numba projects in float64, torch in float32: they draw the
            same winner in all but a few pixels in ten thousand (points within a rounding of a
            pixel boundary).

    Returns:
        ``PointRender`` with depth (B, H, W) float32 metres (0 = none) and point_idx (B, H, W)
        int64 (-1 = none). Tensors follow ``points``' device.

    Raises:
        InputError: wrongly shaped points, K, cam_to_world, normals or image_size, or near <= 0.

    Example:
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> r = render_point_depth(torch.tensor([[0.0, 0, 1], [0, 0, 2]]), K, torch.eye(4)[None], (3, 3))
        >>> r.depth[0].tolist(), int(r.point_idx[0, 1, 1])
        ([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], 0)
        >>> render_point_depth(torch.tensor([[0.0, 0, 1]]), K, torch.eye(4)[None], (3, 3), radius_px=1).depth[0, 0].tolist()
        [1.0, 1.0, 1.0]
    """
    Kb, b, h, w = _check_inputs(points, K, cam_to_world, image_size)
    if normals is not None and normals.shape != points.shape:
        raise InputError(
            f"normals must be (N, 3) like points {tuple(points.shape)}; got {tuple(normals.shape)}"
        )
    if not near > 0:
        raise InputError(f"near must be > 0 metres; got {near}")
    if backend not in BACKENDS:
        raise InputError(f"unknown render backend {backend!r}; valid: {', '.join(BACKENDS)}")
    numba_ok = points.device.type == "cpu" and points.dtype == torch.float32
    if backend == "numba" and not numba_ok:
        raise InputError(
            f"backend='numba' renders float32 CPU points; got {points.dtype} on {points.device}"
        )
    if backend != "torch" and numba_ok:
        return _render_numba(
            points,
            Kb,
            cam_to_world,
            (h, w),
            float(radius),
            int(radius_px),
            int(max_radius_px),
            float(near),
            normals,
            cull=cull_back_faces,
            close=close,
            plane_depth=plane_depth,
        )
    chunk = max(1, _CHUNK_PIXELS // (h * w))
    if b > chunk:  # a few frames at a time: the buffers stay in cache (~1.4× faster per frame)
        parts = [
            render_point_depth(
                points,
                Kb[i : i + chunk],
                cam_to_world[i : i + chunk],
                (h, w),
                radius,
                radius_px,
                max_radius_px,
                near,
                normals,
                cull_back_faces=cull_back_faces,
                close=close,
                plane_depth=plane_depth,
                backend="torch",
            )
            for i in range(0, b, chunk)
        ]
        return PointRender(*(torch.cat(t) for t in zip(*parts)))
    n = points.shape[0]
    cam = _world_to_camera(points, cam_to_world)  # (B, 3, N)
    dt = cam.dtype
    fx, fy = Kb[:, 0, 0].to(dt), Kb[:, 1, 1].to(dt)  # (B,)
    cx, cy = Kb[:, 0, 2].to(dt), Kb[:, 1, 2].to(dt)
    z_all = cam[:, 2]  # (B, N)
    front = z_all > near
    inv_z = torch.where(front, z_all, 1.0).reciprocal_()
    u_all = cam[:, 0] * inv_z * fx[:, None] + cx[:, None]  # (B, N) pixel column
    v_all = cam[:, 1] * inv_z * fy[:, None] + cy[:, None]
    # a cheap superset first (any splat up to max_radius_px reaching the image), exact below
    m = float(max(max_radius_px, radius_px)) + 1.0
    coarse = front & (u_all > -m) & (u_all < w - 1 + m) & (v_all > -m) & (v_all < h - 1 + m)
    entry = coarse.view(-1).nonzero().squeeze(1)  # (E1,) flat frame · N + point
    frame, point = entry // n, entry % n
    z = z_all.reshape(-1).index_select(0, entry)
    u = torch.round(u_all.reshape(-1).index_select(0, entry))  # nearest pixel centre
    v = torch.round(v_all.reshape(-1).index_select(0, entry))
    r_px = fx[frame] * (radius / z) if radius > 0 else torch.zeros_like(z)
    if radius_px > 0:
        r_px = r_px.clamp_min(float(radius_px))
    r = quantize_splat_radius(r_px, max_radius_px)  # (E1,) int64 in {0, 1, 2, 4, ...}
    keep = (u >= -r) & (u <= w - 1 + r) & (v >= -r) & (v <= h - 1 + r)
    if normals is not None and cull_back_faces:
        centres = cam_to_world[:, :3, 3].to(dt)[frame]  # (E1, 3)
        keep &= ((centres - points[point]) * normals.to(dt)[point]).sum(-1) > 0
    sel = keep.nonzero().squeeze(1)
    entry, z, r, u, v = entry[sel], z[sel], r[sel], u[sel].long(), v[sel].long()  # (E,)
    frame, point = entry // n, entry % n
    e = z.shape[0]
    if e >= 2**31 - 1:  # pragma: no cover - ranks are int32
        raise InputError(f"too many points in view of one chunk of frames: {e} >= 2^31 - 1")
    if e == 0:  # nothing in view
        empty = torch.zeros(b, h, w, dtype=torch.float32, device=points.device)
        return PointRender(empty, torch.full((b, h, w), -1, device=points.device))
    # Rank the entries by (z, position in (frame, point) order): the nearest point wins and the
    # lower point index wins equal depths. The z-buffer holds int32 ranks (half the memory
    # traffic of 64-bit keys), rank E = no point, and every per-pixel answer is one gather from
    # a small (E + 1,) table whose last row is the answer for "no point".
    order = torch.arange(e, device=z.device)
    key = (z.to(torch.float32).view(torch.int32).to(torch.int64) << 32) | order  # (E,) unique
    by_rank = torch.argsort(key)  # (E,) entry of each rank
    rank = torch.empty_like(by_rank).scatter_(0, by_rank, order).to(torch.int32)  # (E,)
    pix = (frame * (h + 2 * r) + v + r) * (w + 2 * r) + u + r  # (E,) in the (+r, +r) padding

    def table(values: Tensor, none: float) -> Tensor:  # (E + 1, ...) per rank, then "no point"
        tail = torch.full_like(values[:1], none)
        return torch.cat([values[by_rank], tail])

    counts = torch.bincount(_level_code(r), minlength=1).tolist()
    levels = [0 if c == 0 else 1 << (c - 1) for c, k in enumerate(counts) if k > 0] or [0]
    bufs = _Buffers(b, h, w, 2 * levels[-1], points.device)
    ranks = _min_splat(rank, pix, r, levels, bufs, h, w, e)  # (B, H, W) int32 view of bufs
    if close and levels[-1] > 0:
        lev = table(r.to(torch.int8), -1).index_select(0, ranks.reshape(-1).long())
        lev = lev.view(b, h, w)
        ranks = _max_splat(ranks.clone(), lev, levels, bufs)
    flat = ranks.reshape(-1).long()  # (B·H·W,) index_select is fastest with int64
    point_idx = table(point, -1).index_select(0, flat).view(b, h, w)
    depth = table(z.to(torch.float32), 0.0).index_select(0, flat).view(b, h, w)
    if plane_depth and normals is not None:
        planes = _inverse_depth_planes(cam, normals, cam_to_world, Kb, entry, frame, point)
        planes = torch.cat([planes[by_rank], planes.new_tensor([[0.0, 0.0, -1.0]])])
        reach: Tensor | float = float(radius)  # metres: one splat radius
        if radius_px > 0:
            per = torch.clamp_min(radius_px * z / fx[frame], float(radius))
            reach = table(per.to(torch.float32), 0.0).index_select(0, flat).view(b, h, w)
        depth = _plane_depth(depth, flat, planes, reach, not close)
    return PointRender(depth, point_idx)


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads for the numba kernel's frames."""
    if workers not in _POOLS:
        _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix="ovmap-splat")
    return _POOLS[workers]


def _render_numba(
    points: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    size: tuple[int, int],
    radius: float,
    radius_px: int,
    max_radius_px: int,
    near: float,
    normals: Tensor | None,
    *,
    cull: bool,
    close: bool,
    plane_depth: bool,
) -> PointRender:
    """``render_point_depth`` on the CPU: each frame is one ``splat_frame`` call, frames in
    parallel threads (``torch.get_num_threads()`` of them; the kernel releases the GIL)."""
    b, (h, w) = cam_to_world.shape[0], size
    K64 = K.to(torch.float64).numpy()
    pose = cam_to_world.to(torch.float64).numpy()
    use_normals = normals is not None
    nrm = normals.to(torch.float32).contiguous().numpy() if use_normals else _NO_ROWS
    pts = points.contiguous().numpy()
    depth = torch.empty(b, h, w, dtype=torch.float32)
    index = torch.empty(b, h, w, dtype=torch.int64)
    d_np, i_np = depth.numpy(), index.numpy()
    r32 = np.float32(radius)
    far, nearer = (r32, np.float32(radius / 6)) if not close else (np.float32(radius / 6), r32)

    def one(f: int) -> None:
        splat_frame(
            pts,
            np.ascontiguousarray(pose[f, :3, :3]),
            np.ascontiguousarray(pose[f, :3, 3]),
            K64[f, 0, 0],
            K64[f, 1, 1],
            K64[f, 0, 2],
            K64[f, 1, 2],
            h,
            w,
            r32,
            radius_px,
            max_radius_px,
            np.float32(near),
            close,
            use_normals and cull,
            use_normals and plane_depth,
            nrm,
            far,
            nearer,
            d_np[f],
            i_np[f],
        )

    workers = min(b, max(1, torch.get_num_threads()))
    if workers == 1:
        for f in range(b):
            one(f)
    else:
        list(_pool(workers).map(one, range(b)))
    return PointRender(depth, index)


def _level_code(r: Tensor) -> Tensor:
    """0 for radius 0, else 1 + log2(r), for radii that are powers of two."""
    _, exponent = torch.frexp(r.to(torch.float32))
    return torch.where(r > 0, exponent.long(), 0)


class _Buffers:
    """Two flat int32 buffers of (B, H + pad, W + pad) shared by the splat and the closing."""

    def __init__(self, b: int, h: int, w: int, pad: int, device: torch.device):
        size = b * (h + pad) * (w + pad)
        self.shape = (b, h + pad, w + pad)
        self.main = torch.empty(size, dtype=torch.int32, device=device)
        self.spare = torch.empty(size, dtype=torch.int32, device=device)

    def start(self, fill: int) -> Tensor:
        """The main buffer as (B, H + pad, W + pad), filled with ``fill``."""
        return self.main.fill_(fill).view(self.shape)


def _pass(acc: Tensor, spare: Tensor, a: int, op) -> Tensor:
    """One 2-tap pass ``x[i] = op(x[i], x[i + a])`` along W, then along H, without allocating.

    Args:
        acc: (B, Hc, Wc) contiguous view at the start of its flat buffer.
        spare: the other flat buffer (scratch for the W pass).
        a: offset in pixels.
        op: ``torch.minimum`` or ``torch.maximum``.

    Returns:
        (B, Hc - a, Wc - a) view at the start of ``acc``'s buffer.
    """
    b, hc, wc = acc.shape
    tmp = spare[: b * hc * (wc - a)].view(b, hc, wc - a)
    op(acc[:, :, : wc - a], acc[:, :, a:], out=tmp)
    out = acc.view(-1)[: b * (hc - a) * (wc - a)].view(b, hc - a, wc - a)  # acc is consumed
    op(tmp[:, : hc - a], tmp[:, a:], out=out)
    return out


def _min_splat(
    rank: Tensor,
    pix: Tensor,
    r: Tensor,
    levels: list[int],
    bufs: _Buffers,
    h: int,
    w: int,
    empty: int,
) -> Tensor:
    """(B, H, W) int32 per-pixel minimum rank over square splats (see the module docstring).

    Args:
        rank: (E,) int32 rank of each entry (0 = nearest).
        pix: (E,) int64 flat position of each entry in a (B, H + 2r, W + 2r) buffer, its splat's
            centre shifted by (+r, +r): the forward window ``[i, i + 2r]`` then covers
            ``[u - r, u + r]``.
        r: (E,) int64 quantised radius of each entry.
        levels: the sorted distinct values of ``r``.
        bufs: buffers padded by ``2 · levels[-1]``.
        empty: the rank of "no point", larger than every rank.

    Returns:
        A view into ``bufs.main``; ``empty`` where no splat reaches.
    """
    acc = bufs.start(empty)  # (B, H + 2r, W + 2r) while drawing level r
    for level, offsets in zip(reversed(levels), reversed(_pass_plan(levels))):
        sel = r == level
        # In-place min into the live buffer, exact and deterministic on integer ranks (scatter.py's
        # scatter_min would allocate fresh bins and an argmin per level; the rank is the arg).
        acc.view(-1).scatter_reduce_(0, pix[sel], rank[sel], reduce="amin")
        for a in offsets:
            acc = _pass(acc, bufs.spare, a, torch.minimum)
    return acc


def _max_splat(ranks: Tensor, lev: Tensor, levels: list[int], bufs: _Buffers) -> Tensor:
    """(B, H, W) the closing: each covered pixel max-splats its own rank over its own radius.

    Args:
        ranks: (B, H, W) int32 min-splatted ranks; "no point" is the largest rank, so such
            pixels stay empty. Not a view into ``bufs``.
        lev: (B, H, W) int8 radius of each pixel's winner (a value of ``levels``), -1 = no
            point (such pixels push nothing).
        levels: sorted distinct radii.
        bufs: buffers padded by ``2 · levels[-1]``.
    """
    h, w = ranks.shape[1:]
    acc = bufs.start(-1)
    for level, offsets in zip(reversed(levels), reversed(_pass_plan(levels))):
        if level > 0:  # radius-0 pixels only push onto themselves: the final max covers them
            window = acc[:, level : level + h, level : level + w]
            torch.maximum(window, torch.where(lev == level, ranks, -1), out=window)
        for a in offsets:
            acc = _pass(acc, bufs.spare, a, torch.maximum)
    return torch.maximum(acc, ranks)


def _inverse_depth_planes(
    cam: Tensor,
    normals: Tensor,
    cam_to_world: Tensor,
    K: Tensor,
    entry: Tensor,
    frame: Tensor,
    point: Tensor,
) -> Tensor:
    """(E, 3) float32 ``(a, b, c)`` with ``1 / depth = a·u + b·v + c`` on each entry's tangent plane.

    Args:
        cam: (B, 3, N) camera coordinates of the points (metres).
        normals: (N, 3) world normals (any sign).
        cam_to_world: (B, 4, 4); K: (B, 3, 3).
        entry: (E,) int64 flat ``frame · N + point`` of each entry, ascending (so grouped by
            frame); frame, point: (E,) int64.

    A plane ``n · X = n · p`` meets the ray ``X = depth · ((u - cx) / fx, (v - cy) / fy, 1)``
    where ``1 / depth`` is affine in (u, v). A plane through the camera centre (seen exactly
    edge-on) keeps the point's own depth.
    """
    dt = cam.dtype
    n_cam = normals.to(dt).index_select(0, point)  # (E, 3) world normals, rotated per frame:
    R = cam_to_world[:, :3, :3].to(dt)
    counts = torch.bincount(frame, minlength=R.shape[0]).tolist()
    for f, part in enumerate(torch.split(n_cam, counts)):  # a loop over the B frames
        part.copy_(part @ R[f])  # Rᵀ n, row-wise
    x, y, z = (cam[:, i].reshape(-1).index_select(0, entry) for i in range(3))
    offset = (n_cam * torch.stack([x, y, z], 1)).sum(1)  # (E,) n · p
    flat = offset.abs() < 1e-9
    inv = torch.where(flat, 0.0, torch.where(flat, 1.0, offset).reciprocal())
    fx, fy, cx, cy = (
        K[:, i, j].to(dt).index_select(0, frame) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))
    )
    a = n_cam[:, 0] * inv / fx
    b = n_cam[:, 1] * inv / fy
    c = torch.where(flat, z.reciprocal(), n_cam[:, 2] * inv - a * cx - b * cy)
    return torch.stack([a, b, c], 1).to(torch.float32)


def _plane_depth(
    depth: Tensor, win: Tensor, planes: Tensor, reach: Tensor | float, farther: bool
) -> Tensor:
    """(B, H, W) float32 depth where each pixel's ray meets its winner's tangent plane.

    Args:
        depth: (B, H, W) float32 winner depths, 0 = no point.
        win: (B·H·W,) int32 winner rank per pixel.
        planes: (E + 1, 3) inverse-depth planes (``_inverse_depth_planes``) by rank; the last
            row, for "no point", gives a negative depth and leaves the pixel alone.
        reach: metres the plane depth may move against the splat's bias, a number or
            (B, H, W) per pixel.
        farther: the winner is its window's nearest point, so the surface lies beyond it: the
            plane depth may go up to ``reach`` beyond the winner's depth and a sixth of that in
            front of it (a window's extreme point can lie a little on the pixel's near side).
            False: the closing's farthest point, the other way round.
    """
    b, h, w = depth.shape
    cols = torch.arange(w, device=depth.device, dtype=torch.float32)
    rows = torch.arange(h, device=depth.device, dtype=torch.float32).view(h, 1)
    a, bv, c = (planes[:, i].contiguous().index_select(0, win).view(b, h, w) for i in range(3))
    inv = torch.addcmul(c, a, cols).addcmul_(bv, rows)  # (B, H, W) 1 / plane depth
    z_plane = inv.reciprocal_()
    far, near = (reach, reach / 6) if farther else (reach / 6, reach)
    z_new = torch.clamp(z_plane, min=depth - near, max=depth + far)
    return torch.where(z_plane > 0, z_new, depth)


def shade_points(
    render: PointRender, colors: Tensor, background: tuple[int, int, int] = (255, 255, 255)
) -> Tensor:
    """Colours a ``PointRender`` with per-point colours.

    Args:
        render: output of ``render_point_depth``.
        colors: (N, 3) uint8 per-point colours.
        background: colour of pixels no point covers.

    Returns:
        (B, H, W, 3) uint8 images.

    Example:
        >>> r = PointRender(torch.tensor([[[0.0, 1.0]]]), torch.tensor([[[-1, 0]]]))
        >>> shade_points(r, torch.tensor([[9, 9, 9]], dtype=torch.uint8), (0, 0, 0))[0, 0].tolist()
        [[0, 0, 0], [9, 9, 9]]
    """
    idx = render.point_idx
    bg = torch.tensor(background, dtype=torch.uint8, device=colors.device)
    out = colors[idx.clamp_min(0)]
    return torch.where((idx >= 0)[..., None], out, bg)
