"""The scene mesh as a scan has it: fused from the frames' raw depth, with ScanNet-style
segment-aggregated GT (``make_synthetic_scene(..., mesh="reconstructed")``).

A ScanNet mesh (``_vh_clean_2.ply``) is a BundleFusion reconstruction: only surfaces some frame
saw exist, touching objects are one surface, the geometry carries the sensor's noise, and the GT
was painted by annotators on the Segmentator's segments of that very mesh. ``reconstruct_mesh``
builds the same from a synthetic scene:

1. **Fusion.** Every frame's raw depth (the scene's sensor artefacts: noise growing with z²,
   holes on reflective surfaces, grazing and boundary dropouts, the range cut) and its rendered
   colour are integrated into a sparse TSDF (``ovmap.ops.tsdf.fuse_tsdf_blocks``; voxel
   ``VOXEL`` = 2 cm, truncation ``TRUNCATION`` = 6 cm, one observation suffices), and marching
   cubes extracts the mesh: vertex spacing ≈ 2 cm like ScanNet's, vertex colours averaged from
   the frames (shading included, as in a scan). Connected components of fewer than
   ``MIN_COMPONENT`` vertices (floaters from noise and silhouettes) are removed, as ScanNet's
   cleaning does.
2. **Drift** (optional, ``SyntheticPreset.fuse_drift``, on in the ``scannet`` preset): the poses
   used to fuse are the frames' poses composed with a smooth BundleFusion-like error
   (``drift_poses``): a translation that starts at 0 and wanders smoothly to at most
   ``fuse_drift`` metres, and a rotation about the camera of at most ``fuse_drift / 0.02 · 0.5``
   degrees, both low-frequency (three sinusoids over the trajectory). The frames keep their
   true poses, so a frame's depth lands on the reconstruction only up to that error, as a real
   scan's frames land on its mesh only up to the fusion's inconsistency.
3. **Provisional labels.** Each vertex takes the GT id of the nearest face of the exact mesh
   (``label_vertices``) when that face lies within ``tolerance`` (the truncation, plus twice the
   drift), else 0 (unannotated).
4. **Aggregation.** The Segmentator (``ovmap.ops.superpoints.segment_mesh`` with ScanNet's
   settings, kThresh 0.01, segMinVerts 20) segments the reconstruction, and every segment takes
   the id owning most of its vertices (``aggregate_segments``; 0 may win), so every segment
   carries exactly one GT id and GT boundaries follow segments as in ScanNet's aggregation.

The frames are unaffected: they stay ray-cast from the exact mesh (what the sensor saw of the
true world). Everything is deterministic: the fusion's output is put in a canonical order and
the drift is drawn from the scene's own random stream.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, FrameSource
from ovmap.errors import InputError
from ovmap.ops.superpoints import segment_mesh
from ovmap.ops.tsdf import FusedMesh, fuse_tsdf_blocks
from ovmap.synthetic.mesh import SyntheticMesh
from ovmap.utils.params import check, choices

VOXEL = 0.02
"""TSDF voxel size in metres (ScanNet-like ≈ 2 cm vertex spacing)."""
TRUNCATION = 0.06
"""TSDF truncation in metres (3 voxels). A voxel behind a surface is updated only within the
truncation along the ray, so a surface seen at a glancing angle θ keeps its zero crossing only
when voxel ≤ truncation · sin θ: 3 voxels keep every surface seen above 19.5° (2 voxels lost
box tops seen at 20°); it also clears the depth noise's σ at the 4 m range cut, 2.4 cm."""
MIN_COMPONENT = 50
"""Connected components of fewer vertices are removed (floaters; ScanNet's ``vh_clean`` too)."""
SEGMENT_K_THRESH, SEGMENT_MIN_VERTS = 0.01, 20
"""The Segmentator settings of ScanNet's ``*.0.010000.segs.json`` files."""
DRIFT_DEG_PER_M = 0.5 / 0.02
"""Rotation drift per metre of translation drift (0.5° at 2 cm)."""
MeshKind = Literal["exact", "reconstructed"]
MESH_KINDS = choices(MeshKind)


class Reconstruction(NamedTuple):
    """A synthetic scene's mesh fused from its frames, with segment-aggregated GT.

    Attributes:
        vertices: (N, 3) float32 metres, world frame (of the fusing poses), Z up.
        faces: (F, 3) int64 triangles.
        colors: (N, 3) uint8 vertex colours from the frames.
        vertex_ids: (N,) int64 GT ``label_id * 1000 + instance``, 0 = unannotated; constant
            over each segment.
        segments: (N,) int64 the Segmentator's segment of each vertex as ScanNet's
            ``segIndices`` (the segment's root vertex index).
        provisional_ids: (N,) int64 each vertex's own label before aggregation (nearest exact
            face within the tolerance, else 0).
    """

    vertices: Tensor
    faces: Tensor
    colors: Tensor
    vertex_ids: Tensor
    segments: Tensor
    provisional_ids: Tensor


def check_mesh_kind(mesh: object) -> str:
    """``mesh`` if it is ``exact`` or ``reconstructed``; else an ``InputError`` naming both."""
    return str(check("dataset.mesh", MeshKind, mesh))


def label_tolerance(drift: float, trunc: float = TRUNCATION) -> float:
    """How far (metres) a reconstructed vertex may lie from its exact face and keep its id:
    the truncation (the farthest a fused surface strays from the depth) plus twice the drift."""
    return float(trunc) + 2.0 * float(drift)


def drift_poses(poses: Tensor, amplitude: float, rng: np.random.Generator) -> Tensor:
    """The poses with a smooth BundleFusion-like drift: what a reconstruction fused them with.

    Each pose becomes ``[R(s) R_t | c_t + d(s)]`` for trajectory parameter s = t / (T - 1):
    the camera is turned about its own centre by R(s) and moved by d(s). Both start at 0 and are
    sums of three sinusoids of 0.5–2 periods over the trajectory with random phases, scaled so
    that max |d| = ``amplitude`` metres and the largest angle of R is
    ``amplitude · DRIFT_DEG_PER_M`` degrees.

    Args:
        poses: (T, 4, 4) camera-to-world.
        amplitude: largest translation error, metres (0 = the poses unchanged).
        rng: the drift's random stream.

    Returns:
        (T, 4, 4) camera-to-world in ``poses``' dtype.

    Example:
        >>> poses = torch.eye(4).expand(5, 4, 4).clone()
        >>> drifted = drift_poses(poses, 0.02, np.random.default_rng(0))
        >>> round(float((drifted[:, :3, 3] - poses[:, :3, 3]).norm(dim=1).max()), 4)
        0.02
        >>> bool(torch.equal(drifted[0], poses[0]))  # the first frame defines the world
        True
    """
    if not (math.isfinite(amplitude) and amplitude >= 0):
        raise InputError(f"drift amplitude must be a finite number >= 0; got {amplitude!r}")
    t = poses.shape[0]
    if amplitude == 0 or t < 2:
        return poses.clone()
    s = np.linspace(0.0, 1.0, t)[:, None]  # (T, 1)

    def smooth_curve() -> np.ndarray:
        """(T, 3) a low-frequency curve through 0 at s = 0, largest norm 1."""
        freq = rng.uniform(0.5, 2.0, (3, 1, 3))  # periods over the trajectory
        phase = rng.uniform(0, 2 * np.pi, (3, 1, 3))
        weight = rng.normal(0, 1, (3, 1, 3))
        curve = (weight * np.sin(2 * np.pi * freq * s[None] + phase)).sum(0)  # (T, 3)
        curve = curve - curve[:1]
        return curve / max(float(np.linalg.norm(curve, axis=1).max()), 1e-12)

    shift = amplitude * smooth_curve()  # (T, 3) metres
    angle = np.deg2rad(amplitude * DRIFT_DEG_PER_M) * smooth_curve()  # (T, 3) axis-angle
    rot = torch.from_numpy(_rotations(angle))  # (T, 3, 3)
    out = poses.to(torch.float64).clone()
    out[:, :3, :3] = rot @ out[:, :3, :3]
    out[:, :3, 3] += torch.from_numpy(shift)
    return out.to(poses.dtype)


def _rotations(axis_angle: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices of (T, 3) axis-angle vectors (Rodrigues)."""
    theta = np.linalg.norm(axis_angle, axis=1)[:, None, None]  # (T, 1, 1)
    k = axis_angle / np.maximum(theta[:, 0], 1e-12)
    skew = np.zeros((axis_angle.shape[0], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    skew = skew - skew.transpose(0, 2, 1)
    return np.eye(3) + np.sin(theta) * skew + (1 - np.cos(theta)) * skew @ skew


class _PosedFrames(Sequence):
    """``frames`` read with other poses (the fusing poses), everything else as rendered."""

    def __init__(self, frames: FrameSource, poses: Tensor):
        self.frames, self.poses = frames, poses

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        frame = self.frames[i]
        return dataclasses.replace(frame, cam_to_world=self.poses[i].to(frame.cam_to_world.dtype))


def drop_small_components(mesh: FusedMesh, min_vertices: int) -> FusedMesh:
    """The mesh without its connected components of fewer than ``min_vertices`` vertices
    (vertex and face order otherwise kept).

    Example:
        >>> tri = FusedMesh(torch.rand(4, 3), torch.zeros(4, 3, dtype=torch.uint8),
        ...                 torch.tensor([[0, 1, 2]]))
        >>> drop_small_components(tri, 3).faces.tolist()  # vertex 3 has no face
        [[0, 1, 2]]
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n, faces = mesh.points.shape[0], mesh.faces.numpy()
    ring = np.stack([faces[:, 0], faces[:, 1], faces[:, 2]], 1).reshape(-1)  # (3F,)
    nxt = faces[:, [1, 2, 0]].reshape(-1)
    graph = coo_matrix((np.ones(ring.shape[0], np.int8), (ring, nxt)), shape=(n, n))
    _, component = connected_components(graph, directed=False)  # (N,)
    keep = np.bincount(component)[component] >= min_vertices  # (N,)
    if keep.all():
        return mesh
    rank = np.cumsum(keep) - 1
    face_keep = keep[faces[:, 0]]  # a face's three vertices share a component
    keep_t = torch.from_numpy(keep)
    return FusedMesh(
        mesh.points[keep_t],
        mesh.colors[keep_t],
        torch.from_numpy(rank[faces[face_keep]].astype(np.int64)),
    )


def label_vertices(points: Tensor, exact: SyntheticMesh, tolerance: float) -> Tensor:
    """(N,) int64 GT id of the exact mesh's face nearest each point, 0 beyond ``tolerance``.

    Args:
        points: (N, 3) float32 metres.
        exact: the scene's exact mesh (its ``face_ids`` are the GT ids).
        tolerance: metres.

    Example:
        >>> from ovmap.synthetic import primitives as pr
        >>> square = pr.grid_rect((0, 0, 0), (1, 0, 0), (0, 1, 0), 0.5)
        >>> n, f = len(square.vertices), len(square.faces)
        >>> exact = SyntheticMesh(torch.from_numpy(square.vertices).float(),
        ...     torch.from_numpy(square.faces), torch.zeros(n, 3, dtype=torch.uint8),
        ...     torch.full((n,), 5001), torch.full((f,), 5001), torch.zeros(f, dtype=torch.bool),
        ...     torch.tensor([1]))
        >>> label_vertices(torch.tensor([[0.5, 0.5, 0.01], [0.5, 0.5, 0.3]]), exact, 0.05).tolist()
        [5001, 0]
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(exact.vertices.numpy()),
        o3d.core.Tensor(exact.faces.numpy().astype(np.uint32)),
    )
    query = np.ascontiguousarray(points.detach().cpu().numpy(), dtype=np.float32)
    hit = scene.compute_closest_points(o3d.core.Tensor(query))
    face = torch.from_numpy(hit["primitive_ids"].numpy().astype(np.int64))
    dist = torch.from_numpy(np.linalg.norm(hit["points"].numpy() - query, axis=1))
    return torch.where(dist <= tolerance, exact.face_ids[face], 0)


def aggregate_segments(segments: Tensor, ids: Tensor) -> Tensor:
    """(N,) int64: each point's segment's majority id (ScanNet's aggregation of segments).

    Ties go to the larger id. 0 (unannotated) competes like any id.

    Args:
        segments: (N,) int64 segment of each point (any ids, e.g. ``segIndices``).
        ids: (N,) int64 >= 0 provisional id of each point.

    Example:
        >>> aggregate_segments(torch.tensor([4, 4, 4, 9, 9]), torch.tensor([1, 2, 2, 0, 7])).tolist()
        [2, 2, 2, 7, 7]
    """
    if segments.shape != ids.shape or segments.ndim != 1:
        raise InputError(
            f"segments and ids must both be (N,); got {tuple(segments.shape)} and "
            f"{tuple(ids.shape)}"
        )
    if ids.numel() == 0:
        return ids.clone()
    _, seg = torch.unique(segments, return_inverse=True)  # (N,) 0..S-1
    values, label = torch.unique(ids, return_inverse=True)  # (L,), (N,)
    span = values.shape[0]
    pair, counts = torch.unique(seg * span + label, return_counts=True)  # (P,) sorted
    seg_of, label_of = pair // span, pair % span
    order = torch.argsort(seg_of * (int(counts.max()) + 1) + counts, stable=True)  # last wins
    majority = torch.empty(int(seg.max()) + 1, dtype=torch.int64, device=ids.device)
    majority[seg_of[order]] = label_of[order]  # ascending writes: the largest count lands last
    return values[majority[seg]]


def reconstruct_mesh(
    exact: SyntheticMesh,
    frames: FrameSource,
    drift: float = 0.0,
    rng: np.random.Generator | None = None,
    max_depth: float = 4.0,
    voxel: float = VOXEL,
    trunc: float = TRUNCATION,
    tolerance: float | None = None,
) -> Reconstruction:
    """Fuses the frames' raw depth into a mesh and gives it ScanNet-style aggregated GT.

    See the module docstring for the steps.

    Args:
        exact: the exact mesh the frames were rendered from (GT ids per face).
        frames: the scene's frames with their sensor artefacts (each read once).
        drift: the fusing poses' largest translation drift, metres (0 = the frames' poses).
        rng: the drift's random stream (needed when ``drift > 0``).
        max_depth: depth beyond this is not fused, metres.
        voxel: TSDF voxel, metres.
        trunc: TSDF truncation, metres.
        tolerance: how far a vertex may lie from its exact face and still take its id, metres;
            None = ``label_tolerance(drift, trunc)``.

    Returns:
        The ``Reconstruction``.

    Raises:
        InputError: no surface could be fused, or ``drift > 0`` without ``rng``.
    """
    poses = frames.poses()
    if drift > 0:
        if rng is None:
            raise InputError("reconstruct_mesh: drift > 0 needs the drift's rng")
        poses = drift_poses(poses, drift, rng)
    fused = drop_small_components(
        fuse_tsdf_blocks(_PosedFrames(frames, poses), voxel, trunc, max_depth), MIN_COMPONENT
    )
    if tolerance is None:
        tolerance = label_tolerance(drift, trunc)
    provisional = label_vertices(fused.points, exact, tolerance)  # (N,)
    segments = segment_mesh(fused.points, fused.faces, SEGMENT_K_THRESH, SEGMENT_MIN_VERTS)
    return Reconstruction(
        vertices=fused.points,
        faces=fused.faces,
        colors=fused.colors,
        vertex_ids=aggregate_segments(segments, provisional),
        segments=segments,
        provisional_ids=provisional,
    )
