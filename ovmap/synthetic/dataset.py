"""`make_synthetic_scene` and `SyntheticDataset`: the embedded benchmark as `Scene`s."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ovmap.data.base import Dataset
from ovmap.data.types import GroundTruth, Scene
from ovmap.errors import InputError
from ovmap.synthetic.artefacts import SensorArtefacts
from ovmap.synthetic.layout import Layout, make_layout
from ovmap.synthetic.mesh import SyntheticMesh, build_mesh
from ovmap.synthetic.objects import class_ids
from ovmap.synthetic.presets import SyntheticPreset, resolve_preset
from ovmap.synthetic.reconstruct import (
    SEGMENT_K_THRESH,
    SEGMENT_MIN_VERTS,
    TRUNCATION,
    VOXEL,
    MeshKind,
    check_mesh_kind,
    label_tolerance,
    reconstruct_mesh,
)
from ovmap.synthetic.render import SyntheticFrameSource
from ovmap.synthetic.trajectory import make_trajectory, scannet_intrinsics

# independent random streams per scene seed, so e.g. a colour change leaves the layout alone
_LAYOUT, _COLORS, _CAMERA, _DRIFT = 0, 1, 2, 3


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream])


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or int(seed) < 0:
        raise InputError(f"synthetic scene seed must be an int >= 0; got {seed!r}")
    return int(seed)


def object_table(
    layout: Layout, mesh: SyntheticMesh, vertex_ids: torch.Tensor | None = None
) -> dict[int, dict]:
    """Per instance number: class, label id, GT id, world bbox, reflective flag and support.

    Walls and floor are listed too (``structure: True``). ``bbox`` is ``[[x0, y0, z0],
    [x1, y1, z1]]`` metres of the instance's vertices in the exact mesh (its true extent, what
    the frames show); ``num_vertices`` is the number of vertices with its GT id in the scene's
    mesh (``vertex_ids``; 0 when a reconstruction lost it); ``support`` is the instance it
    rests on, 0 for the floor, -1 for a wall.

    Args:
        layout: the furnished room.
        mesh: the exact mesh.
        vertex_ids: (N,) the scene mesh's GT ids when it is not ``mesh`` (a reconstruction).
    """
    ids = mesh.vertex_ids
    inst = ids % 1000
    order = torch.argsort(inst)
    counts = torch.bincount(inst, minlength=int(inst.max()) + 1)
    starts = torch.cumsum(counts, 0) - counts
    if vertex_ids is None:
        scene_counts = counts
    else:
        scene_counts = torch.bincount(vertex_ids % 1000, minlength=counts.shape[0])
    table: dict[int, dict] = {}
    names = {v: k for k, v in class_ids().items()}
    placed = {o.instance: o for o in layout.objects}
    for k in mesh.instances.tolist():
        rows = order[int(starts[k]) : int(starts[k] + counts[k])]
        v = mesh.vertices[rows]
        label = int(ids[rows[0]]) // 1000
        entry = {
            "class": names[label],
            "label_id": label,
            "gt_id": label * 1000 + k,
            "bbox": [v.min(0).values.tolist(), v.max(0).values.tolist()],
            "num_vertices": int(scene_counts[k]),
            "reflective": bool(placed[k].spec.reflective) if k in placed else False,
            "structure": k not in placed,
        }
        if k in placed:
            entry["support"] = int(placed[k].support)
        table[k] = entry
    return table


def make_synthetic_layout(
    preset: str | SyntheticPreset = "default", seed: int = 0, **overrides
) -> Layout:
    """The furnished room of ``make_synthetic_scene(preset, seed, **overrides)``, without mesh or frames.

    Example:
        >>> layout = make_synthetic_layout("scannet", seed=3)
        >>> 15 <= len(layout.objects) <= 40
        True
    """
    return make_layout(resolve_preset(preset, overrides), _rng(_check_seed(seed), _LAYOUT))


def make_synthetic_scene(
    preset: str | SyntheticPreset = "default",
    seed: int = 0,
    artefacts: SensorArtefacts | Mapping | None = None,
    mesh: str = "exact",
    **overrides,
) -> Scene:
    """Generates a furnished room, its dense mesh with GT and a lazy handheld RGB-D scan of it.

    The same (preset, seed, overrides, mesh) always give the same mesh, GT, poses and frames.
    The frames are always ray-cast from the exact mesh (the true world); ``mesh`` picks what
    the scene's points, faces, colours and GT are.

    Args:
        preset: a preset name (``tiny``, ``default``, ``scannet``) or a ``SyntheticPreset``.
        seed: scene seed (>= 0).
        artefacts: depth-sensor artefacts of ``frames.load``; None = the defaults (all on),
            ``SensorArtefacts.none()`` = clean depth; a mapping of field names is accepted.
        mesh: ``exact``: every object's complete gridded primitives at the preset's spacing,
            surfaces no frame sees included. ``reconstructed``: the mesh a scan has, fused from
            the frames' raw depth (2 cm TSDF, observed surfaces only, touching objects one
            surface, fused with the preset's ``fuse_drift``) with GT aggregated over its
            Segmentator segments, which come as ``superpoints``
            (``ovmap.synthetic.reconstruct``). It renders every frame once more to fuse it.
        **overrides: ``SyntheticPreset`` fields to change (``frames=20``, ``image_size=(120, 160)``).

    Returns:
        A ``Scene`` named ``synthetic_<preset>_s<seed>`` with points (N, 3) float32 metres
        (Z up, floor at z = 0), colors (N, 3) uint8, faces (F, 3) int64, gt (per-vertex
        ``label_id * 1000 + instance``; walls label 1, floor label 3), frames a
        ``SyntheticFrameSource``, superpoints (N,) int64 (``reconstructed`` only: the
        segments its GT was aggregated from, as ScanNet's ``segIndices``; else None) and
        ``meta`` holding ``preset``, ``seed``, ``params`` (the preset's fields),
        ``artefacts``, ``room_size``, ``objects`` (see ``object_table``) and ``contacts``
        ((a, b, "on" | "against") instance pairs); ``reconstructed`` adds ``mesh`` and
        ``reconstruction`` (voxel, truncation, label tolerance, segment settings, drift, the
        exact mesh's size).

    Raises:
        InputError: unknown preset (the message lists the valid ones) or mesh kind, bad
            override or seed.

    Example:
        >>> scene = make_synthetic_scene("tiny", seed=0, frames=2)
        >>> scene.name, len(scene.frames)
        ('synthetic_tiny_s0', 2)
    """
    params = resolve_preset(preset, overrides)
    seed = _check_seed(seed)
    mesh_kind = check_mesh_kind(mesh)
    if artefacts is None:
        artefacts = SensorArtefacts()
    elif isinstance(artefacts, Mapping):
        artefacts = SensorArtefacts.from_dict(artefacts)
    elif not isinstance(artefacts, SensorArtefacts):
        raise InputError(
            f"artefacts must be SensorArtefacts, a dict or None; got {type(artefacts).__name__}"
        )
    layout = make_synthetic_layout(params, seed)
    exact = build_mesh(layout, params.spacing, _rng(seed, _COLORS))
    poses = make_trajectory(
        layout,
        params.frames,
        params.loops,
        params.camera_height,
        params.pitch_deg,
        _rng(seed, _CAMERA),
    )
    h, w = params.image_size
    frames = SyntheticFrameSource(
        exact,
        torch.from_numpy(poses).to(torch.float32),
        scannet_intrinsics(h, w),
        (h, w),
        artefacts,
        seed,
    )
    points, colors, faces, ids, segments = (
        exact.vertices,
        exact.colors,
        exact.faces,
        exact.vertex_ids,
        None,
    )
    extra = {}
    if mesh_kind == "reconstructed":
        recon = reconstruct_mesh(
            exact,
            frames,
            drift=params.fuse_drift,
            rng=_rng(seed, _DRIFT),
            max_depth=artefacts.max_depth,  # the fusion's range cut, with or without the sensor's
        )
        points, colors, faces, ids, segments = (
            recon.vertices,
            recon.colors,
            recon.faces,
            recon.vertex_ids,
            recon.segments,
        )
        extra = {
            "mesh": mesh_kind,
            "reconstruction": {
                "voxel": VOXEL,
                "truncation": TRUNCATION,
                "label_tolerance": label_tolerance(params.fuse_drift),
                "segments": {"k_thresh": SEGMENT_K_THRESH, "seg_min_verts": SEGMENT_MIN_VERTS},
                "fuse_drift": params.fuse_drift,
                "exact_vertices": int(exact.vertices.shape[0]),
                "exact_faces": int(exact.faces.shape[0]),
            },
        }
    meta = {
        "generator": "ovmap.synthetic",
        "preset": params.name,
        "seed": seed,
        "params": dataclasses.asdict(params),
        "artefacts": dataclasses.asdict(artefacts),
        "room_size": [float(x) for x in layout.size],
        "objects": object_table(layout, exact, None if mesh_kind == "exact" else ids),
        "contacts": [list(c) for c in layout.contacts],
        **extra,
    }
    return Scene(
        name=f"synthetic_{params.name}_s{seed}",
        points=points,
        colors=colors,
        faces=faces,
        frames=frames,
        gt=GroundTruth(ids),
        superpoints=segments,
        meta=meta,
    )


class SyntheticDataset(Dataset):
    """The embedded synthetic benchmark: one generated scene per seed (``dataset=synthetic``).

    Args:
        preset: preset name (``tiny``, ``default``, ``scannet``).
        seeds: scene seeds, one scene each, in run order.
        artefacts: ``SensorArtefacts`` fields to change from their defaults, e.g.
            ``{"reflective_holes": false}``; None = defaults.
        preset_overrides: ``SyntheticPreset`` fields to change (for Hydra, which cannot pass
            ``**overrides``), merged under ``**overrides``.
        mesh: ``exact`` (every object's complete primitives) or ``reconstructed`` (fused from
            the frames, GT aggregated over its segments); see ``make_synthetic_scene``.
        **overrides: ``SyntheticPreset`` fields to change (``frames=20``).

    Example:
        >>> ds = SyntheticDataset("tiny", seeds=(0, 1), frames=2)
        >>> ds.scene_names()
        ['synthetic_tiny_s0', 'synthetic_tiny_s1']
    """

    name = "synthetic"

    def __init__(
        self,
        preset: str = "default",
        seeds: tuple[int, ...] = (0,),
        artefacts: dict | None = None,
        preset_overrides: dict | None = None,
        mesh: MeshKind = "exact",
        **overrides,
    ):
        self.mesh = check_mesh_kind(mesh)
        merged = {**dict(preset_overrides or {}), **overrides}
        merged = {
            k: list(v) if isinstance(v, Sequence) and not isinstance(v, str) else v
            for k, v in merged.items()
        }  # Hydra ListConfig → list
        self.params = resolve_preset(preset, merged)
        if isinstance(seeds, int | np.integer):
            seeds = (seeds,)
        self.seeds = tuple(_check_seed(s) for s in seeds)
        if len(set(self.seeds)) != len(self.seeds):
            raise InputError(f"synthetic seeds must be distinct; got {list(self.seeds)}")
        if artefacts is None or isinstance(artefacts, SensorArtefacts):
            self.artefacts = artefacts or SensorArtefacts()
        else:
            self.artefacts = SensorArtefacts.from_dict(dict(artefacts))

    def scene_names(self) -> list[str]:
        return [f"synthetic_{self.params.name}_s{s}" for s in self.seeds]

    def load_scene(self, name: str) -> Scene:
        match = re.fullmatch(rf"synthetic_{re.escape(self.params.name)}_s(\d+)", name)
        if match is None or int(match.group(1)) not in self.seeds:
            raise InputError(
                f"unknown scene {name!r} in the synthetic dataset (preset {self.params.name}); "
                f"valid: {', '.join(self.scene_names())}"
            )
        return make_synthetic_scene(
            self.params, int(match.group(1)), self.artefacts, mesh=self.mesh
        )
