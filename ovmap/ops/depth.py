"""Synthetic depth I_d' splatted from the scene cloud P and supplemented depth I_sd (paper eq. 1)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.render import render_point_depth
from ovmap.utils.params import choices


def estimate_point_spacing(
    points: Tensor, faces: Tensor | None = None, sample: int = 20000, seed: int = 0
) -> float:
    """The cloud's point spacing in metres: what a splat has to bridge.

    With ``faces`` it is the median edge length of the mesh (a gridded mesh's grid step: two of
    a grid triangle's three edges run along the grid); without, the median distance from a
    random subset of ``sample`` points to their nearest other point (a k-d tree over all
    points). Coincident points (distance 0, e.g. unshared vertices where mesh parts meet) are
    left out of the median.

    Args:
        points: (N, 3) float world points, metres.
        faces: (F, 3) int64 mesh triangles, or None for a bare cloud.
        sample: points whose nearest-neighbour distance is measured (all when N is smaller).
        seed: seed of the subset.

    Returns:
        Spacing in metres (> 0).

    Raises:
        InputError: fewer than 2 distinct points, or badly shaped inputs.

    Example:
        >>> g = torch.stack(torch.meshgrid(torch.arange(10.0), torch.arange(10.0), indexing="ij"), -1)
        >>> pts = torch.cat([g.reshape(-1, 2) * 0.02, torch.zeros(100, 1)], 1)
        >>> round(estimate_point_spacing(pts), 4)
        0.02
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if faces is not None:
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError(f"faces must be (F, 3); got {tuple(faces.shape)}")
        if faces.shape[0] > 0:
            corners = points[faces]  # (F, 3, 3)
            edges = (corners - corners.roll(1, dims=1)).norm(dim=-1).reshape(-1)  # (3F,)
            edges = edges[edges > 0]
            if edges.numel():
                return float(edges.median())
    n = points.shape[0]
    xyz = points.detach().cpu().to(torch.float64).numpy()
    if n < 2:
        raise InputError(f"need at least 2 points to estimate a spacing; got {n}")
    rng = np.random.default_rng(seed)
    subset = xyz if n <= sample else xyz[rng.choice(n, size=sample, replace=False)]
    tree = cKDTree(xyz)
    dist, _ = tree.query(subset, k=min(n, 8))  # (S, k), column 0 is the point itself
    dist = dist[:, 1:]
    nearest = np.where(dist > 1e-9, dist, np.inf).min(axis=1)  # skip coincident points
    nearest = nearest[np.isfinite(nearest)]
    if nearest.size == 0:
        raise InputError("all points coincide: no spacing to estimate")
    return float(np.median(nearest))


def render_synthetic_depth(
    points: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    image_size: tuple[int, int],
    spacing: float,
    *,
    normals: Tensor | None = None,
    splat_scale: float = 1.0,
    close: bool = True,
    max_radius_px: int = 64,
    near: float = 0.05,
    backend: str = "auto",
) -> Tensor:
    """The paper's synthetic depth I_d': the scene cloud splatted into B cameras.

    Each point is a square splat of world radius ``splat_scale · spacing`` (``fx · r / z``
    pixels), rounded down to a power of two (``render_point_depth``). Rounding down keeps more
    than half of it, so ``splat_scale = 1`` still reaches half the spacing, ``fx · spacing / 2z``:
    a grid whose rows run along the image axes is covered without pinholes at any distance.
    A grid turned in the image needs more, ``√2 · spacing`` at 45° (``splat_scale = 1.5``
    covers every turn); rooms seen from an upright camera are mostly axis-aligned. The overhang
    of the splats over farther surfaces is taken back by a morphological closing (``close``),
    and with ``normals`` every pixel gets the depth of its winning point's tangent plane (no
    flat-splat bias on slanted floors and walls). On the synthetic ``scannet`` preset (2.9 cm
    mesh, 640×480) this agrees with ray-cast depth within 3 cm on ~97.7 % of the pixels, no
    pixel stays empty, ~0.05 % come out more than 5 cm too far; for the time a frame takes see
    ``benchmarks/README.md`` (``benchmarks/bench_depth.py``).

    Args:
        points: (N, 3) float scene cloud P, metres.
        K: (B, 3, 3) or (3, 3) intrinsics of the depth images.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        image_size: (H, W) of the depth images.
        spacing: the cloud's point spacing in metres (``estimate_point_spacing``).
        normals: (N, 3) optional point normals (any sign), e.g. mesh vertex normals.
        splat_scale: splat radius in units of ``spacing``.
        close: trim the splats' overhang (``render_point_depth(close=True)``).
        max_radius_px: largest splat radius in pixels (points nearer than
            ``fx · splat_scale · spacing / max_radius_px`` may leave gaps).
        near: points closer than this to the camera plane (metres) are not drawn.
        backend: ``render_point_depth``'s ``auto`` (the numba kernel on the CPU), ``numba`` or
            ``torch``.

    Returns:
        (B, H, W) float32 metres, 0 where no point of P projects.

    Raises:
        InputError: spacing or splat_scale not > 0, or bad shapes.

    Example:
        >>> pts = torch.tensor([[x * 0.1, y * 0.1, 2.0] for x in range(-3, 4) for y in range(-3, 4)])
        >>> K = torch.tensor([[20.0, 0, 4], [0, 20.0, 4], [0, 0, 1]])
        >>> d = render_synthetic_depth(pts, K, torch.eye(4)[None], (9, 9), spacing=0.1)
        >>> d.shape, bool((d[0, 1:-1, 1:-1] == 2.0).all())
        (torch.Size([1, 9, 9]), True)
    """
    if not (spacing > 0 and np.isfinite(spacing)):
        raise InputError(f"spacing must be a positive number of metres; got {spacing}")
    if not splat_scale > 0:
        raise InputError(f"splat_scale must be > 0; got {splat_scale}")
    render = render_point_depth(
        points,
        K,
        cam_to_world,
        image_size,
        radius=float(splat_scale * spacing),
        max_radius_px=max_radius_px,
        near=near,
        normals=normals,
        cull_back_faces=False,
        close=close,
        plane_depth=normals is not None,
        backend=backend,
    )
    return render.depth


SupplementRule = Literal["paper", "fill_holes"]
SUPPLEMENT_RULES = choices(SupplementRule)
"""How ``supplement_depth`` combines raw and synthetic depth: eq. (1) as written, or the
released code's ``np.where(raw == 0, synthetic, raw)``."""


def supplement_depth(raw: Tensor, synthetic: Tensor, rule: str = "paper") -> Tensor:
    """Supplemented depth I_sd: the paper's eq. (1), or the released code's hole filling.

    ``rule="paper"`` is eq. (1) exactly: ``I_sd = I_d'`` where ``I_d == 0`` or ``I_d' == 0``,
    else ``I_d``: raw depth is kept wherever both images have depth, and holes of the raw
    depth are filled from the synthetic one. As written, the equation also gives 0 where the
    cloud has no point even if the raw depth has one (a window the scan never reconstructed);
    that is harmless for the projection lift, which can only attach points of P, and there are
    none to attach there. ``rule="fill_holes"`` is the released code
    (``np.where(raw == 0, synthetic, raw)``): synthetic depth only where raw depth is 0, raw
    depth kept where the cloud has no point (those pixels then reach the unprojection lift).

    Args:
        raw: (B, H, W) float32 sensor depth I_d, metres, 0 = invalid.
        synthetic: (B, H, W) float32 synthetic depth I_d', metres, 0 = no point.
        rule: ``paper`` or ``fill_holes``.

    Returns:
        (B, H, W) float32 supplemented depth I_sd, metres, 0 = invalid.

    Raises:
        InputError: the two are not both (B, H, W) of one shape, or an unknown rule.

    Example:
        >>> raw = torch.tensor([[[0.0, 1.0, 1.0]]]); syn = torch.tensor([[[2.0, 2.0, 0.0]]])
        >>> supplement_depth(raw, syn).tolist(), supplement_depth(raw, syn, "fill_holes").tolist()
        ([[[2.0, 1.0, 0.0]]], [[[2.0, 1.0, 1.0]]])
    """
    if rule not in SUPPLEMENT_RULES:
        raise InputError(
            f"unknown supplement rule {rule!r}; valid rules: {', '.join(SUPPLEMENT_RULES)}"
        )
    if raw.ndim != 3 or raw.shape != synthetic.shape:
        raise InputError(
            "raw and synthetic depth must both be (B, H, W) of one shape; "
            f"got {tuple(raw.shape)} and {tuple(synthetic.shape)}"
        )
    synthetic = synthetic.to(device=raw.device, dtype=raw.dtype)
    take_synthetic = raw == 0
    if rule == "paper":
        take_synthetic.logical_or_(synthetic == 0)
    return torch.where(take_synthetic, synthetic, raw)


def reread_depth(depth: Tensor, scale: float | None = None) -> Tensor:
    """Depth in float64 as a loader dividing its integer image would give it.

    With ``scale`` (the images' units per metre, ScanNet's 1000) float32 metres become
    ``round(d · scale) / scale`` in float64: the released codes' ``uint16 / 1000.0``, exact for
    depth stored in whole units (float32 holds them to well under half a unit). None = the depth
    as given, in float64.

    Args:
        depth: (...) float metres, 0 = invalid.
        scale: units per metre, > 0, or None.

    Returns:
        (...) float64 metres on ``depth``'s device.

    Example:
        >>> d = torch.tensor([1.234], dtype=torch.float32)
        >>> reread_depth(d, 1000).item() == 1234 / 1000.0, reread_depth(d).item() == 1.234
        (True, False)
    """
    d = depth.to(torch.float64)
    if scale is None:
        return d
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"depth scale must be a positive number or None; got {scale!r}")
    return torch.round(d * scale) / scale
