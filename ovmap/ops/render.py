"""Z-buffer point splatting: depth, point-index and colour images of a cloud from B cameras."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.camera import project_to_cameras
from ovmap.ops.scatter import scatter_min


class PointRender(NamedTuple):
    """What a point splat leaves in each pixel.

    Attributes:
        depth: (B, H, W) float32 metres of the nearest splat, 0 = no point.
        point_idx: (B, H, W) int64 index of the point that won the pixel, -1 = none.
    """

    depth: Tensor
    point_idx: Tensor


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
) -> PointRender:
    """Renders a cloud as square splats into a z-buffer (scatter-min of depth per pixel).

    A point covers the pixels within ``r`` of its projection, where ``r`` is the larger of
    ``radius_px`` and the projected world ``radius`` (``fx * radius / z``, so near points get
    larger splats), capped at ``max_radius_px``. Each pixel keeps the nearest covering point.

    Args:
        points: (N, 3) world points, metres.
        K: (B, 3, 3) or (3, 3) intrinsics of the output images.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        image_size: (H, W) of the output.
        radius: splat radius in metres (world units).
        radius_px: minimum splat radius in pixels.
        max_radius_px: cap of the splat radius in pixels.
        near: points closer than this to the camera plane are not drawn.
        normals: (N, 3) optional point normals; points facing away from a camera are culled
            (back-face culling, so single-sided walls don't hide a room seen from outside).

    Returns:
        ``PointRender`` with depth (B, H, W) and point_idx (B, H, W).

    Example:
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> r = render_point_depth(torch.tensor([[0.0, 0, 1], [0, 0, 2]]), K, torch.eye(4)[None], (3, 3))
        >>> r.depth[0].tolist(), int(r.point_idx[0, 1, 1])
        ([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], 0)
    """
    h, w = int(image_size[0]), int(image_size[1])
    if h <= 0 or w <= 0:
        raise InputError(f"image_size must be positive (H, W); got {image_size}")
    b = cam_to_world.shape[0] if cam_to_world.ndim == 3 else 0
    proj = project_to_cameras(points, K, cam_to_world)
    Kb = K if K.ndim == 3 else K.unsqueeze(0).expand(b, 3, 3)
    z = proj.z  # (B, N)
    front = z > near
    frame, point = front.nonzero(as_tuple=True)  # (E,)
    if normals is not None:
        centres = cam_to_world.reshape(-1, 4, 4)[:, :3, 3].to(points.dtype)  # (B, 3)
        facing = ((centres[frame] - points[point]) * normals[point]).sum(-1) > 0
        frame, point = frame[facing], point[facing]
    zf = z[frame, point]
    uc = torch.round(proj.uv[frame, point, 0]).long()
    vc = torch.round(proj.uv[frame, point, 1]).long()
    r = torch.full_like(zf, float(radius_px))
    if radius > 0:
        r = torch.maximum(r, Kb[frame, 0, 0].to(zf.dtype) * radius / zf)
    r = torch.clamp(torch.floor(r), max=max_radius_px).long()  # (E,)
    rmax = int(r.max()) if r.numel() else 0

    size = max(b, 1) * h * w
    best = torch.full((size,), math.inf, dtype=zf.dtype, device=zf.device)
    owner = torch.full((size,), -1, dtype=torch.int64, device=zf.device)
    for dv in range(-rmax, rmax + 1):  # a loop over the few splat offsets, not over points
        for du in range(-rmax, rmax + 1):
            ok = (
                (r >= max(abs(du), abs(dv)))
                & (uc + du >= 0)
                & (uc + du < w)
                & (vc + dv >= 0)
                & (vc + dv < h)
            )
            if not bool(ok.any()):
                continue
            pix = frame[ok] * (h * w) + (vc[ok] + dv) * w + (uc[ok] + du)
            zmin, arg = scatter_min(zf[ok], pix, size)
            better = zmin < best
            best = torch.where(better, zmin, best)
            owner = torch.where(better, point[ok][arg.clamp_min(0)], owner)
    depth = torch.where(torch.isfinite(best), best, torch.zeros_like(best)).to(torch.float32)
    return PointRender(depth.view(max(b, 1), h, w), owner.view(max(b, 1), h, w))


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
    """
    idx = render.point_idx
    bg = torch.tensor(background, dtype=torch.uint8, device=colors.device)
    out = colors[idx.clamp_min(0)]
    return torch.where((idx >= 0)[..., None], out, bg)
