"""Pictures of instance maps: the cloud coloured by instance, drawn with the splat renderer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from torch import Tensor

from ovmap.ops.camera import look_at
from ovmap.ops.render import render_point_depth, shade_points
from ovmap.utils.io import atomic_path


def instance_palette(ids: Tensor, seed: int = 7) -> Tensor:
    """Distinct colours for instance ids: (N,) int64 → (N, 3) uint8; ids < 0 are light grey.

    Example:
        >>> instance_palette(torch.tensor([-1, 0, 0])).tolist()[0]
        [200, 200, 200]
    """
    g = torch.Generator().manual_seed(seed)
    k = int(ids.max()) + 1 if ids.numel() and int(ids.max()) >= 0 else 1
    hues = torch.rand(k, generator=g)
    sat = 0.55 + 0.45 * torch.rand(k, generator=g)
    val = 0.65 + 0.35 * torch.rand(k, generator=g)
    rgb = _hsv_to_rgb(hues, sat, val)  # (K, 3)
    out = torch.full((ids.shape[0], 3), 200, dtype=torch.uint8)
    has = ids >= 0
    out[has] = (rgb[ids[has]] * 255).round().to(torch.uint8)
    return out


def _hsv_to_rgb(h: Tensor, s: Tensor, v: Tensor) -> Tensor:
    i = torch.floor(h * 6) % 6
    f = h * 6 - torch.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = torch.stack(
        [
            torch.stack([v, t, p], -1),
            torch.stack([q, v, p], -1),
            torch.stack([p, v, t], -1),
            torch.stack([p, q, v], -1),
            torch.stack([t, p, v], -1),
            torch.stack([v, p, q], -1),
        ],
        0,
    )  # (6, K, 3)
    return table[i.long(), torch.arange(h.shape[0])]


def overview_cameras(points: Tensor, size: tuple[int, int] = (360, 480)) -> tuple[Tensor, Tensor]:
    """A bird's-eye and an oblique camera framing the cloud (Z up).

    Returns:
        ``(K (3, 3), cam_to_world (2, 4, 4))`` for images of ``size`` (H, W).
    """
    lo, hi = points.min(0).values, points.max(0).values
    centre = (lo + hi) / 2
    extent = float((hi - lo)[:2].max())
    h, w = size
    fov = math.radians(55.0)
    f = 0.5 * min(h, w) / math.tan(fov / 2)
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    dist = 0.5 * extent / math.tan(fov / 2) * 1.15 + float(hi[2] - centre[2])
    top = look_at(
        centre + torch.tensor([0.0, -1e-3, dist]), centre, up=torch.tensor([0.0, 1.0, 0.0])
    )
    diag = torch.tensor([-0.75, -1.0, 0.85])
    eye = centre + diag / diag.norm() * dist * 1.05
    oblique = look_at(eye, centre)
    return K, torch.stack([top, oblique]).to(torch.float32)


def render_views(
    points: Tensor,
    colors: Tensor,
    size: tuple[int, int] = (360, 480),
    normals: Tensor | None = None,
) -> list[np.ndarray]:
    """Renders the coloured cloud from the two overview cameras → list of (H, W, 3) uint8.

    With ``normals`` (N, 3), back-facing points are culled so walls don't hide the room.
    """
    K, poses = overview_cameras(points, size)
    # Splat radius ~ the cloud's spacing seen from afar, so surfaces come out closed.
    render = render_point_depth(
        points, K, poses, size, radius=0.03, radius_px=1, max_radius_px=4, normals=normals
    )
    return [img.numpy() for img in shade_points(render, colors)]


def save_instance_picture(
    path: str | Path,
    points: Tensor,
    point_instance: Tensor,
    gt_instance: Tensor | None = None,
    title: str = "",
    size: tuple[int, int] = (360, 480),
    normals: Tensor | None = None,
) -> Path:
    """Writes a PNG: predicted instances (left) beside GT instances (right), top and oblique rows.

    Args:
        path: output .png path (written atomically).
        points: (N, 3) scene cloud.
        point_instance: (N,) int64 predicted instance per point, -1 = none (grey).
        gt_instance: (N,) int64 GT ids (``label*1000+inst``, 0 = none) or None.
        title: caption drawn on top.
        normals: (N, 3) point normals for back-face culling, or None.
    """
    columns = [("prediction", point_instance)]
    if gt_instance is not None:
        _, gt_dense = torch.unique(gt_instance, return_inverse=True)
        gt_dense = torch.where(gt_instance > 0, gt_dense, torch.full_like(gt_dense, -1))
        columns.append(("ground truth", gt_dense))
    h, w = size
    pad = 24
    canvas = Image.new("RGB", (w * len(columns), 2 * h + pad), "white")
    draw = ImageDraw.Draw(canvas)
    for c, (label, ids) in enumerate(columns):
        for r, view in enumerate(render_views(points, instance_palette(ids), size, normals)):
            canvas.paste(Image.fromarray(view), (c * w, pad + r * h))
        draw.text((c * w + 6, 6), f"{label}  {title}".strip(), fill=(0, 0, 0))
    path = Path(path)
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return path
