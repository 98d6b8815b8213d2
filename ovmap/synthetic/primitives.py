"""Gridded primitives (rectangles, boxes, cylinders, ellipsoids) as dense triangle meshes."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class TriMesh(NamedTuple):
    """A triangle mesh in numpy.

    Attributes:
        vertices: (N, 3) float64 metres.
        faces: (F, 3) int64 indices into ``vertices``, counter-clockwise seen from outside.
    """

    vertices: np.ndarray
    faces: np.ndarray


def _divisions(length: float, spacing: float) -> int:
    return max(1, math.ceil(length / spacing - 1e-9))


def _grid_faces(nu: int, nv: int, wrap_u: bool = False) -> np.ndarray:
    """Triangles of a vertex grid indexed ``i * (nv + 1) + j`` (i along u, j along v).

    With ``wrap_u`` the grid has ``nu`` rows and row ``nu`` is row 0 (a closed ring).
    Winding makes the normal point along ``du × dv``.
    """
    rows = nu if wrap_u else nu + 1
    idx = np.arange(rows * (nv + 1)).reshape(rows, nv + 1)
    nxt = np.roll(idx, -1, axis=0) if wrap_u else idx[1:]
    cur = idx if wrap_u else idx[:-1]
    a, b = cur[:, :-1], nxt[:, :-1]
    c, d = nxt[:, 1:], cur[:, 1:]
    tri = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 0)
    return tri.reshape(-1, 3).astype(np.int64)


def grid_rect(origin, u, v, spacing: float) -> TriMesh:
    """A parallelogram ``origin + s·u + t·v`` (s, t in [0, 1]) gridded at ``spacing``.

    Args:
        origin: (3,) corner, metres.
        u, v: (3,) edge vectors, metres; the face normal is ``u × v``.
        spacing: largest grid step, metres.

    Example:
        >>> m = grid_rect((0, 0, 0), (1, 0, 0), (0, 0.5, 0), 0.25)
        >>> m.vertices.shape, m.faces.shape
        ((15, 3), (16, 3))
    """
    origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    nu, nv = _divisions(np.linalg.norm(u), spacing), _divisions(np.linalg.norm(v), spacing)
    s = np.linspace(0.0, 1.0, nu + 1)[:, None, None]
    t = np.linspace(0.0, 1.0, nv + 1)[None, :, None]
    verts = origin + s * u + t * v  # (nu+1, nv+1, 3)
    return TriMesh(verts.reshape(-1, 3), _grid_faces(nu, nv))


def weld(mesh: TriMesh, tolerance: float) -> TriMesh:
    """Merges vertices closer than ``tolerance`` (on a grid) and drops degenerate triangles."""
    v = mesh.vertices
    q = np.round((v - v.min(0)) / tolerance).astype(np.int64)  # (N, 3)
    key = q[:, 0] + (q[:, 1] << 21) + (q[:, 2] << 42)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[mesh.faces]
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return TriMesh(v[first], faces[keep])


def concat(meshes: list[TriMesh]) -> TriMesh:
    """One mesh holding all of ``meshes`` (vertices are not shared between them)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return TriMesh(
        np.concatenate([m.vertices for m in meshes], 0),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)], 0),
    )


BOX_SIDES = ("-x", "+x", "-y", "+y", "-z", "+z")


def grid_box(lo, hi, spacing: float, skip: tuple[str, ...] = ()) -> TriMesh:
    """An axis-aligned box from corner ``lo`` to ``hi`` with every side gridded at ``spacing``.

    Args:
        lo, hi: (3,) opposite corners, metres.
        spacing: largest grid step, metres.
        skip: sides to leave out (``"-z"`` for a bottom resting on something), from ``BOX_SIDES``.

    Example:
        >>> grid_box((0, 0, 0), (1, 1, 1), 0.5).vertices.shape
        (26, 3)
    """
    x0, y0, z0 = (float(c) for c in lo)
    x1, y1, z1 = (float(c) for c in hi)
    dx, dy, dz = (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, z1 - z0)
    sides = {  # origin, u, v with u × v pointing outwards
        "-x": ((x0, y0, z0), dz, dy),
        "+x": ((x1, y0, z0), dy, dz),
        "-y": ((x0, y0, z0), dx, dz),
        "+y": ((x0, y1, z0), dz, dx),
        "-z": ((x0, y0, z0), dy, dx),
        "+z": ((x0, y0, z1), dx, dy),
    }
    parts = [grid_rect(*sides[s], spacing) for s in BOX_SIDES if s not in skip]
    return weld(concat(parts), spacing * 1e-3)


def grid_cylinder(
    lo, hi, spacing: float, top_scale: float = 1.0, caps: tuple[bool, bool] = (True, True)
) -> TriMesh:
    """A vertical (frustum of a) cylinder inscribed in the box ``lo``..``hi``.

    Args:
        lo, hi: (3,) corners of the bounding box, metres; the bottom radius is half its x extent
            (the y extent is assumed equal).
        spacing: largest grid step, metres.
        top_scale: top radius / bottom radius (1 = cylinder, < 1 = lamp shade or pot).
        caps: (bottom, top) discs to include.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    cx, cy = (lo[:2] + hi[:2]) / 2
    r0 = (hi[0] - lo[0]) / 2
    r1 = r0 * top_scale
    height = hi[2] - lo[2]
    n_around = max(8, _divisions(2 * math.pi * max(r0, r1), spacing))
    n_up = _divisions(math.hypot(height, r0 - r1), spacing)
    theta = np.linspace(0, 2 * math.pi, n_around, endpoint=False)[:, None]
    frac = np.linspace(0, 1, n_up + 1)[None, :]
    radius = r0 + (r1 - r0) * frac
    side = np.stack(
        np.broadcast_arrays(
            cx + radius * np.cos(theta), cy + radius * np.sin(theta), lo[2] + height * frac
        ),
        -1,
    ).reshape(-1, 3)  # (n_around * (n_up+1), 3), u = around (counter-clockwise), v = up
    parts = [TriMesh(side, _grid_faces(n_around, n_up, wrap_u=True))]
    for is_top, (want, r, z) in enumerate(((caps[0], r0, lo[2]), (caps[1], r1, hi[2]))):
        if not want or r <= 0:
            continue
        n_rings = _divisions(r, spacing)
        rr = np.linspace(0, r, n_rings + 1)[None, :]
        disc = np.stack(
            np.broadcast_arrays(
                cx + rr * np.cos(theta), cy + rr * np.sin(theta), np.full_like(rr, z)
            ),
            -1,
        ).reshape(-1, 3)  # ring 0 collapses to the centre; weld removes the degenerate triangles
        faces = _grid_faces(n_around, n_rings, wrap_u=True)
        if is_top:  # counter-clockwise around +z is (around, outward) reversed
            faces = faces[:, ::-1]
        parts.append(TriMesh(disc, faces))
    return weld(concat(parts), spacing * 1e-3)


def grid_ellipsoid(lo, hi, spacing: float) -> TriMesh:
    """An ellipsoid inscribed in the box ``lo``..``hi``, on a latitude/longitude grid."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    centre, radii = (lo + hi) / 2, (hi - lo) / 2
    n_lat = max(4, _divisions(math.pi * radii.max(), spacing))
    n_lon = max(8, _divisions(2 * math.pi * radii[:2].max(), spacing))
    polar = np.linspace(0, math.pi, n_lat + 1)[:, None]
    azim = np.linspace(0, 2 * math.pi, n_lon + 1)[None, :]
    unit = np.stack(
        np.broadcast_arrays(
            np.sin(polar) * np.cos(azim), np.sin(polar) * np.sin(azim), np.cos(polar)
        ),
        -1,
    )  # (n_lat+1, n_lon+1, 3), u = polar (downwards), v = azimuth: u × v points outwards
    mesh = TriMesh((centre + radii * unit).reshape(-1, 3), _grid_faces(n_lat, n_lon))
    return weld(mesh, spacing * 1e-3)
