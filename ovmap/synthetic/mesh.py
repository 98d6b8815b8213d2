"""The scene mesh of a layout: dense gridded primitives with per-vertex GT, colours and materials."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.synthetic import primitives as pr
from ovmap.synthetic.layout import WALL, Layout, PlacedObject
from ovmap.synthetic.objects import Part, class_ids

WALL_COLOR = (214, 208, 196)
FLOOR_COLOR = (150, 122, 92)


@dataclass
class SyntheticMesh:
    """A ScanNet-like scene mesh with what rendering needs per face.

    Attributes:
        vertices: (N, 3) float32 metres, world frame, Z up.
        faces: (F, 3) int64 vertex indices.
        colors: (N, 3) uint8 per-vertex colour.
        vertex_ids: (N,) int64 GT ``label_id * 1000 + instance`` per vertex.
        face_ids: (F,) int64 GT id of the object each face belongs to.
        face_reflective: (F,) bool, True for glass, mirror and screen faces.
        instances: (K,) int64 the instance numbers used (objects, then floor and walls).
    """

    vertices: Tensor
    faces: Tensor
    colors: Tensor
    vertex_ids: Tensor
    face_ids: Tensor
    face_reflective: Tensor
    instances: Tensor


def _wall_gap(layout: Layout, obj: PlacedObject) -> float:
    """Distance in metres from an object's back to the wall it stands against (inf: none)."""
    if obj.wall is None:
        return float("inf")
    lo, hi = obj.aabb
    w, d = layout.size[0], layout.size[1]
    return float([lo[1], w - hi[0], d - hi[1], lo[0]][obj.wall])


def _part_mesh(part: Part, spacing: float, on_something: bool, back_hidden: bool) -> pr.TriMesh:
    hide_bottom = on_something and part.lo[2] <= 1e-6
    if part.kind == "box":
        skip = (
            tuple(part.skip) + (("-z",) if hide_bottom else ()) + (("+y",) if back_hidden else ())
        )
        return pr.grid_box(part.lo, part.hi, spacing, skip=tuple(set(skip)))
    if part.kind == "cylinder":
        return pr.grid_cylinder(
            part.lo, part.hi, spacing, part.top_scale, caps=(not hide_bottom, True)
        )
    if part.kind == "ellipsoid":
        return pr.grid_ellipsoid(part.lo, part.hi, spacing)
    raise InputError(f"unknown part kind {part.kind!r}; expected box, cylinder or ellipsoid")


def _shade(rng: np.random.Generator, base, n: int, spread: float = 5.0) -> np.ndarray:
    """(n, 3) float colours: ``base`` with a per-vertex brightness wobble and channel noise."""
    gain = 1.0 + rng.normal(0, 0.03, (n, 1))
    return np.asarray(base, np.float64) * gain + rng.normal(0, spread, (n, 3))


def build_mesh(layout: Layout, spacing: float, rng: np.random.Generator) -> SyntheticMesh:
    """Meshes every part of every object, the floor and the four walls at ``spacing``.

    Object k gets GT id ``label_id * 1000 + k``; the floor (label 3) and the walls (label 1)
    get the instance numbers after the objects. Vertices are not shared between parts.

    Args:
        layout: the furnished room.
        spacing: vertex spacing, metres.
        rng: colour noise.
    """
    ids = class_ids()
    verts, faces, colors, vids, fids, refl = [], [], [], [], [], []
    offset = 0

    def add(mesh: pr.TriMesh, color: np.ndarray, gt: int, reflective: bool) -> None:
        nonlocal offset
        verts.append(mesh.vertices)
        faces.append(mesh.faces + offset)
        colors.append(color)
        vids.append(np.full(len(mesh.vertices), gt, np.int64))
        fids.append(np.full(len(mesh.faces), gt, np.int64))
        refl.append(np.full(len(mesh.faces), reflective))
        offset += len(mesh.vertices)

    for obj in layout.objects:
        gt = ids[obj.spec.name] * 1000 + obj.instance
        against_wall = _wall_gap(layout, obj) < 0.03
        back = float(obj.spec.hi[1])
        for part in obj.spec.parts:
            hidden = against_wall and part.hi[1] >= back - 1e-6  # nobody sees behind furniture
            local = _part_mesh(part, spacing, obj.support != WALL, hidden)
            mesh = pr.TriMesh(obj.to_world(local.vertices), local.faces)
            add(mesh, _shade(rng, part.color, len(mesh.vertices)), gt, part.reflective)

    w, d, h = (float(x) for x in layout.size)
    k = len(layout.objects)
    floor = pr.grid_rect((0, 0, 0), (w, 0, 0), (0, d, 0), spacing)
    planks = 10 * np.sin(2 * np.pi * floor.vertices[:, :1] / 0.17 + rng.uniform(0, 6))
    add(
        floor,
        _shade(rng, FLOOR_COLOR, len(floor.vertices)) + planks,
        ids["floor"] * 1000 + k + 1,
        False,
    )
    walls = [  # inner faces, normals into the room
        ((0, 0, 0), (0, 0, h), (w, 0, 0)),
        ((w, 0, 0), (0, 0, h), (0, d, 0)),
        ((w, d, 0), (0, 0, h), (-w, 0, 0)),
        ((0, d, 0), (0, 0, h), (0, -d, 0)),
    ]
    for n, (origin, u, v) in enumerate(walls):
        wall = pr.grid_rect(origin, u, v, spacing)
        tint = np.asarray(WALL_COLOR) + rng.normal(0, 6, 3)
        add(wall, _shade(rng, tint, len(wall.vertices), 3.0), ids["wall"] * 1000 + k + 2 + n, False)

    return SyntheticMesh(
        vertices=torch.from_numpy(np.concatenate(verts).astype(np.float32)),
        faces=torch.from_numpy(np.concatenate(faces)),
        colors=torch.from_numpy(np.clip(np.concatenate(colors), 0, 255).round().astype(np.uint8)),
        vertex_ids=torch.from_numpy(np.concatenate(vids)),
        face_ids=torch.from_numpy(np.concatenate(fids)),
        face_reflective=torch.from_numpy(np.concatenate(refl)),
        instances=torch.arange(1, k + 6, dtype=torch.int64),
    )
