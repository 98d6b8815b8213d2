"""Pictures of instance maps: the cloud coloured by instance, drawn with the splat renderer."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from torch import Tensor

from ovmap.compare import (
    FALSE_POSITIVE_COLOR,
    IGNORED_COLOR,
    MISSED_COLOR,
    NONE_COLOR,
    Comparison,
    ap_line,
    compare_instances,
    error_colors,
    scene_ap,
)
from ovmap.errors import InputError
from ovmap.ops.camera import look_at
from ovmap.ops.render import render_point_depth, shade_points
from ovmap.utils.colour import hsv_to_rgb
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
    rgb = hsv_to_rgb(hues, sat, val)  # (K, 3)
    out = torch.full((ids.shape[0], 3), 200, dtype=torch.uint8)
    has = ids >= 0
    out[has] = (rgb[ids[has]] * 255).round().to(torch.uint8)
    return out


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


TOP_HIT = (230, 30, 30)
"""The best hit of a query, or the selected instance."""
OTHER_HIT = (255, 175, 90)
"""The other hits of a query."""


def highlight_colors(colors: Tensor, point_instance: Tensor, instances: Sequence[int]) -> Tensor:
    """(N, 3) uint8: the scene in grey (its shading kept), the first of ``instances`` red and
    the others orange (a query's hits in ``ovmap-query``'s pictures and in the viewer).

    Example:
        >>> out = highlight_colors(torch.zeros(3, 3, dtype=torch.uint8), torch.tensor([0, 1, -1]), [1])
        >>> out.tolist()
        [[110, 110, 110], [230, 30, 30], [110, 110, 110]]
    """
    lum = torch.as_tensor(colors).to(torch.float32) @ torch.tensor([0.299, 0.587, 0.114])
    grey = (110 + 0.45 * lum).clamp(0, 255).to(torch.uint8)
    out = grey[:, None].expand(-1, 3).clone()
    for rank, k in reversed(list(enumerate(instances))):
        out[point_instance == k] = torch.tensor(
            TOP_HIT if rank == 0 else OTHER_HIT, dtype=torch.uint8
        )
    return out


LegendItem = tuple[tuple[int, int, int] | None, str]
"""A legend line: a colour swatch (None = no swatch) and its text."""

_PAD = 6
_LINE = 18


def _font(size: int = 13) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)  # FreeType's bundled font (Pillow >= 10.1)
    except (TypeError, OSError):  # an older Pillow, or one without FreeType: the bitmap font
        return ImageFont.load_default()


def draw_text(draw: ImageDraw.ImageDraw, xy: tuple[int, int], text: str, font=None) -> None:
    """Draws ``text`` in black; characters the font cannot draw become ``?``."""
    font = font or _font()
    try:
        draw.text(xy, text, fill=(0, 0, 0), font=font)
    except UnicodeEncodeError:  # the bitmap fallback font is latin-1 only
        draw.text(xy, text.encode("latin-1", "replace").decode("latin-1"), fill=(0, 0, 0))


def views_top(num_title_lines: int) -> int:
    """The y pixel where ``compose_picture``'s first row of views starts."""
    return _PAD + _LINE * num_title_lines + _LINE


def compose_picture(
    path: str | Path,
    columns: Sequence[tuple[str, Sequence[np.ndarray]]],
    title_lines: Sequence[str] = (),
    legend: Sequence[LegendItem] = (),
) -> Path:
    """Writes a PNG of rendered views, atomically: title lines on top, one column per entry
    (its caption, then its views stacked), legend lines (with colour swatches) below.

    Every picture ovmap draws goes through here: the run's instance pictures (prediction and
    ground truth in error colours, ``save_instance_picture``) and ``ovmap-query``'s answers.

    Args:
        path: output .png.
        columns: ``(caption, [view (H, W, 3) uint8, ...])``; all views the same size.
        title_lines: lines above the columns (the scene, its AP).
        legend: ``(colour or None, text)`` lines below them.
    """
    if not columns or not columns[0][1]:
        raise InputError("compose_picture needs at least one column with one view")
    h, w = columns[0][1][0].shape[:2]
    rows = max(len(views) for _, views in columns)
    top = _PAD + _LINE * len(title_lines)
    body = views_top(len(title_lines)) + rows * h
    width = w * len(columns)
    canvas = Image.new("RGB", (width, body + _PAD + _LINE * len(legend) + _PAD), "white")
    draw = ImageDraw.Draw(canvas)
    font = _font()
    for i, line in enumerate(title_lines):
        draw_text(draw, (_PAD, _PAD + i * _LINE), line, font)
    for c, (caption, views) in enumerate(columns):
        draw_text(draw, (c * w + _PAD, top + 2), caption, font)
        for r, view in enumerate(views):
            canvas.paste(Image.fromarray(view), (c * w, top + _LINE + r * h))
    for i, (colour, text) in enumerate(legend):
        y = body + _PAD + i * _LINE
        x = _PAD
        if colour is not None:
            draw.rectangle([x, y + 2, x + 12, y + 14], fill=tuple(colour), outline=(90, 90, 90))
            x += 18
        draw_text(draw, (x, y), text, font)
    path = Path(path)
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return path


def error_legend(comparison: Comparison) -> list[LegendItem]:
    """The legend of an error-coloured picture or view: colours, counts, merged and split."""
    c = comparison
    items: list[LegendItem] = [
        (None, "same colour on both sides = a matched pair (IoU > 0.5); " + c.summary()),
        (
            FALSE_POSITIVE_COLOR,
            f"false positive: a prediction matching no GT ({int(c.false_positive.sum())})",
        ),
        (MISSED_COLOR, f"missed: a GT instance no prediction matches ({int(c.missed.sum())})"),
        (
            IGNORED_COLOR,
            f"ignored by the evaluator: mostly unannotated or < 100 points ({int(c.ignored.sum())})",
        ),
        (NONE_COLOR, "no instance / unannotated"),
    ]
    return items + [(None, line) for line in c.legend()]


def save_instance_picture(
    path: str | Path,
    points: Tensor,
    point_instance: Tensor,
    gt_instance: Tensor | None = None,
    title: str = "",
    size: tuple[int, int] = (360, 480),
    normals: Tensor | None = None,
    scores: Tensor | None = None,
    base: str = "scannet200",
) -> Path:
    """Writes a PNG: predicted instances (left) beside GT instances (right), top and oblique
    rows, atomically.

    With ground truth, both sides are in error colours (``ovmap.compare``): each matched pair
    in one colour on both sides, false positives red, missed GT purple; the title line carries
    the scene's class-agnostic AP / AP50 / AP25 and the legend names merged and split
    instances. Without it, the prediction alone in instance colours.

    Args:
        path: output .png path (written atomically).
        points: (N, 3) scene cloud.
        point_instance: (N,) int64 predicted instance per point, -1 = none (grey).
        gt_instance: (N,) int64 GT ids (``label*1000+inst``, 0 = none) or None.
        title: the first title line (the scene's name).
        normals: (N, 3) point normals for back-face culling, or None.
        scores: (K,) instance confidences the AP ranks by; None = 1.0 each (the paper's).
        base: the benchmark whose classes count as GT (``ovmap.compare.compare_instances``).
    """
    if gt_instance is None:
        views = render_views(points, instance_palette(point_instance), size, normals)
        return compose_picture(path, [("prediction", views)], [title] if title else [])
    k = scores.numel() if scores is not None else None
    comparison = compare_instances(point_instance, gt_instance, num_instances=k, base=base)
    pred_colors, gt_colors = error_colors(comparison, point_instance, gt_instance)
    ap = scene_ap(point_instance, gt_instance, scores, name=title or "scene", base=base)
    line = ap_line(ap)
    columns = [
        ("prediction", render_views(points, pred_colors, size, normals)),
        ("ground truth", render_views(points, gt_colors, size, normals)),
    ]
    return compose_picture(path, columns, [t for t in (title, line) if t], error_legend(comparison))
