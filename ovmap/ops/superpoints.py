"""Mesh superpoints: Felzenszwalb segmentation on vertex normals (ScanNet Segmentator semantics).

``segment_mesh`` reproduces ``segmentator.cpp``, the C++ tool ScanNet used to make its
``*.segs.json`` files, step by step:

1. face unit normals ``n_f = normalize(cross(p1 - p0, p2 - p0))``;
2. vertex normals: the running mean ``n_v += (n_f - n_v) / count_v`` of the incident unit face
   normals, **not** renormalised (a vertex on a fold has ``|n_v| < 1``; a vertex without faces
   keeps 0);
3. three directed edges per face, in face order, exactly as the tool lists them:
   ``(v0, v1), (v0, v2), (v2, v1)`` (edges shared by two faces appear twice). The weight of
   ``(a, b)`` is ``w = 1 - n_a · n_b``, squared when ``n_b · normalize(p_b - p_a) > 0`` (the
   tool's convex case: squaring lowers weights below 1, so convex folds join more readily than
   concave ones);
4. edges sorted by ascending weight;
5. Felzenszwalb's union-find: a component of size s has threshold ``w_last + k_thresh / s``
   (initially ``k_thresh``); an edge joins its two components when its weight is <= both
   thresholds (union by rank, as the reference implementation);
6. a second pass over the sorted edges joins every edge whose two components are not both of
   ``seg_min_verts`` vertices or more;
7. each vertex's segment is its component's root vertex index (ScanNet's ``segIndices``).

Arithmetic runs in the points' dtype, op for op as the tool writes it (float32 points give the
tool's float32 weights bit for bit; the vertex-normal mean is its running ``lerp``, which a
sum / count would not round alike). Where we differ from the C++ tool:

* **Ties.** The tool sorts with ``std::sort``, which is not stable: the order of edges of
  exactly equal weight is whatever its introsort leaves. ``tie_order`` says which order we take.
  ``"stable"`` (the default) sorts stably: equal weights keep face order (edge ``3 f + j``), the
  tool's output had it used ``std::stable_sort``. ``"std_sort"`` replays GCC libstdc++'s
  ``std::sort`` move for move (``ovmap.ops.stdsort``), which gives the tool's own output as
  built with g++ for float32 points (whose weights are the tool's bit for bit; a binary built
  against libc++ or MSVC's library orders ties otherwise).
  Edges of equal weight are mostly the two copies of one shared edge, whose order changes the
  root ids but not the partition; on meshes with exactly flat regions (ScanNet's scans have a
  few, synthetic scenes many) distinct edges tie too, and partitions can differ (reported: 3-4
  of some 350 segments per ScanNet scene).
* **Degenerate faces** (zero area) give NaN normals in the tool, which poison the vertex normals
  and leave ``std::sort``'s order undefined. Here such a face adds no normal (and is not counted
  in the mean); its edges are kept. A zero-length edge (two vertices at the same place) is never
  convex, as in the tool (its NaN direction fails the ``> 0`` test).

The union-find pass and the running normal mean are sequential: they run as numba kernels over
numpy arrays on the CPU; the rest is vectorised numpy. Results come back on the points' device.
Reading and writing ScanNet's ``segs.json`` format is file I/O and lives in ``ovmap.data.segs``.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numba
import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.scatter import scatter_min
from ovmap.ops.stdsort import stable_argsort, std_sort_order
from ovmap.utils.params import choices

TieOrder = Literal["stable", "std_sort"]
TIE_ORDERS = choices(TieOrder)

_NO_FACES = (
    "superpoints=felzenszwalb needs a mesh with faces; this scene has a bare cloud (no faces)"
)


class MeshEdges(NamedTuple):
    """The Segmentator's directed edge list, three per face in face order.

    Edge ``3 f + j`` of face f = (v0, v1, v2) is (v0, v1), (v0, v2), (v2, v1) for j = 0, 1, 2.

    Attributes:
        a: (3F,) int64 first vertex of each edge.
        b: (3F,) int64 second vertex.
        weight: (3F,) float, points' dtype: ``1 - n_a · n_b``, squared on convex edges.
    """

    a: Tensor
    b: Tensor
    weight: Tensor


def _check_mesh(points: Tensor, faces: Tensor | None) -> Tensor:
    if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise InputError(f"points must be an (N, 3) tensor; got {shape}")
    if points.dtype not in (torch.float32, torch.float64):
        raise InputError(f"points must be float32 or float64; got {points.dtype}")
    if faces is None or not isinstance(faces, Tensor) or faces.numel() == 0:
        raise InputError(_NO_FACES)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"faces must be (F, 3) triangles; got {tuple(faces.shape)}")
    if faces.is_floating_point() or faces.is_complex() or faces.dtype == torch.bool:
        raise InputError(f"faces must be an integer tensor; got {faces.dtype}")
    n = points.shape[0]
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= n:
        raise InputError(f"faces index vertices {lo}..{hi}, outside 0..{n - 1} (N = {n} points)")
    if not bool(torch.isfinite(points).all()):
        bad = int((~torch.isfinite(points)).any(dim=1).sum())
        raise InputError(f"points must be finite; {bad} of {n} have NaN or inf coordinates")
    return faces.to(torch.int64)


def _face_unit_normals(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals, written op for op as the tool's ``cross`` (NaN if degenerate)."""
    p0, p1, p2 = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    u, v = p1 - p0, p2 - p0  # (F, 3)
    c = np.stack(
        [
            u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
            u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
            u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
        ],
        axis=1,
    )
    length = np.sqrt(c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1] + c[:, 2] * c[:, 2])  # (F,)
    with np.errstate(invalid="ignore", divide="ignore"):
        return c / length[:, None]


@numba.njit(cache=True)
def _running_mean_normals(num_vertices: int, faces: np.ndarray, face_n: np.ndarray) -> np.ndarray:
    """The tool's ``normals[v] = lerp(normals[v], n_f, 1 / (count[v] + 1))`` over faces in order.

    Sequential on purpose: the running mean rounds differently from a sum / count, and
    reproducing the tool's float32 weights bit for bit keeps its edge order where weights tie.
    Degenerate faces (NaN normal) are skipped.
    """
    normals = np.zeros((num_vertices, 3), dtype=face_n.dtype)
    count = np.zeros(num_vertices, dtype=face_n.dtype)
    one = np.ones(1, dtype=face_n.dtype)[0]
    for f in range(faces.shape[0]):
        if np.isnan(face_n[f, 0]):
            continue
        for j in range(3):
            v = faces[f, j]
            t = one / (count[v] + one)
            s = one - t
            for d in range(3):
                normals[v, d] = t * face_n[f, d] + s * normals[v, d]
            count[v] += one
    return normals


def _normals_np(points: Tensor, faces: Tensor) -> tuple[np.ndarray, np.ndarray]:
    p = np.ascontiguousarray(points.detach().cpu().numpy())
    f = np.ascontiguousarray(faces.detach().cpu().numpy())
    return p, _running_mean_normals(p.shape[0], f, _face_unit_normals_numba(p, f))


def segmentator_vertex_normals(points: Tensor, faces: Tensor) -> Tensor:
    """(N, 3) running mean of the unit normals of each vertex's faces, not renormalised.

    Computed as the tool does, in the points' dtype: ``n_v += (n_f - n_v) / count_v`` over the
    faces in order (as ``lerp``). Degenerate (zero-area) faces are left out; a vertex without
    faces keeps 0.

    Args:
        points: (N, 3) float vertices.
        faces: (F, 3) int64 triangles.

    Returns:
        (N, 3) in the points' dtype and device; ``|n_v| < 1`` wherever a vertex's faces disagree.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> n = segmentator_vertex_normals(pts, torch.tensor([[0, 1, 2], [0, 3, 1]]))
        >>> n[0].tolist(), n[2].tolist()
        ([0.0, 0.5, 0.5], [0.0, 0.0, 1.0])
    """
    _, normals = _normals_np(points, faces)
    return torch.from_numpy(normals).to(points.device)


def _edges_np(p: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, ...]:
    a = faces[:, [0, 0, 2]].reshape(-1)  # (3F,)
    b = faces[:, [1, 2, 1]].reshape(-1)
    na, nb = normals[a], normals[b]  # (3F, 3)
    d = p[b] - p[a]  # (3F, 3)
    length = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])  # (3F,)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / length[:, None]  # zero-length edge → NaN, and NaN > 0 is False: never convex
    dot = na[:, 0] * nb[:, 0] + na[:, 1] * nb[:, 1] + na[:, 2] * nb[:, 2]
    dot2 = nb[:, 0] * d[:, 0] + nb[:, 1] * d[:, 1] + nb[:, 2] * d[:, 2]
    weight = 1 - dot
    weight = np.where(dot2 > 0, weight * weight, weight)
    return a, b, weight


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _edge_weight(p, normals, u, v, one):
    """One directed edge's weight, op for op as ``_edges_np``."""
    dx, dy, dz = p[v, 0] - p[u, 0], p[v, 1] - p[u, 1], p[v, 2] - p[u, 2]
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / length, dy / length, dz / length  # 0 length: NaN, never convex
    dot = normals[u, 0] * normals[v, 0] + normals[u, 1] * normals[v, 1]
    dot = dot + normals[u, 2] * normals[v, 2]
    dot2 = normals[v, 0] * dx + normals[v, 1] * dy
    dot2 = dot2 + normals[v, 2] * dz
    w = one - dot
    return w * w if dot2 > 0 else w


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _edges_numba(p, faces, normals):
    """``_edges_np`` in one pass: the same float ops in the same order (bit-identical weights,
    tested), without its nine (3F, 3) temporaries."""
    f = faces.shape[0]
    a = np.empty(3 * f, np.int64)
    b = np.empty(3 * f, np.int64)
    weight = np.empty(3 * f, p.dtype)
    one = p.dtype.type(1)
    for i in range(f):
        v0, v1, v2 = faces[i, 0], faces[i, 1], faces[i, 2]
        a[3 * i], b[3 * i] = v0, v1
        a[3 * i + 1], b[3 * i + 1] = v0, v2
        a[3 * i + 2], b[3 * i + 2] = v2, v1
        weight[3 * i] = _edge_weight(p, normals, v0, v1, one)
        weight[3 * i + 1] = _edge_weight(p, normals, v0, v2, one)
        weight[3 * i + 2] = _edge_weight(p, normals, v2, v1, one)
    return a, b, weight


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _face_unit_normals_numba(p, faces):
    """``_face_unit_normals`` in one pass, op for op (bit-identical, tested)."""
    out = np.empty((faces.shape[0], 3), p.dtype)
    for i in range(faces.shape[0]):
        i0, i1, i2 = faces[i, 0], faces[i, 1], faces[i, 2]
        ux, uy, uz = p[i1, 0] - p[i0, 0], p[i1, 1] - p[i0, 1], p[i1, 2] - p[i0, 2]
        vx, vy, vz = p[i2, 0] - p[i0, 0], p[i2, 1] - p[i0, 1], p[i2, 2] - p[i0, 2]
        cx = uy * vz - uz * vy
        cy = uz * vx - ux * vz
        cz = ux * vy - uy * vx
        length = np.sqrt(cx * cx + cy * cy + cz * cz)
        out[i, 0], out[i, 1], out[i, 2] = cx / length, cy / length, cz / length
    return out


def segmentator_edges(points: Tensor, faces: Tensor) -> MeshEdges:
    """The Segmentator's weighted edge list of a mesh (three directed edges per face).

    Args:
        points: (N, 3) float vertices.
        faces: (F, 3) int64 triangles.

    Returns:
        ``MeshEdges`` with (3F,) ``a``, ``b`` and ``weight`` in face order, on points' device.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> e = segmentator_edges(pts, torch.tensor([[0, 1, 2]]))
        >>> e.a.tolist(), e.b.tolist(), e.weight.tolist()
        ([0, 0, 2], [1, 2, 1], [0.0, 0.0, 0.0])
    """
    p, normals = _normals_np(points, faces)
    a, b, w = _edges_np(p, faces.detach().cpu().numpy(), normals)
    return MeshEdges(*(torch.from_numpy(x).to(points.device) for x in (a, b, w)))


@numba.njit(cache=True)
def _find(parent: np.ndarray, x: int) -> int:
    # The reference's find: walk to the root, then point x (only x) at it.
    y = x
    while y != parent[y]:
        y = parent[y]
    parent[x] = y
    return y


@numba.njit(cache=True)
def _join(parent: np.ndarray, rank: np.ndarray, size: np.ndarray, x: int, y: int) -> None:
    if rank[x] > rank[y]:
        parent[y] = x
        size[x] += size[y]
    else:
        parent[x] = y
        size[y] += size[x]
        if rank[x] == rank[y]:
            rank[y] += 1


@numba.njit(cache=True)
def _felzenszwalb_roots(
    num_vertices: int,
    a: np.ndarray,
    b: np.ndarray,
    weight: np.ndarray,
    k_thresh: float,
    seg_min_verts: int,
) -> np.ndarray:
    """Union-find over edges sorted by weight, then the small-segment pass; (N,) root per vertex.

    ``k_thresh`` must have ``weight``'s dtype so that thresholds round like the C++ floats.
    """
    parent = np.arange(num_vertices)
    rank = np.zeros(num_vertices, dtype=np.int64)
    size = np.ones(num_vertices, dtype=np.int64)
    thresh = np.empty(num_vertices, dtype=weight.dtype)
    thresh[:] = k_thresh
    for i in range(a.shape[0]):
        ra = _find(parent, a[i])
        rb = _find(parent, b[i])
        if ra != rb and weight[i] <= thresh[ra] and weight[i] <= thresh[rb]:
            _join(parent, rank, size, ra, rb)
            ra = _find(parent, ra)
            thresh[ra] = size[ra]  # int → float in weight's dtype, as C++'s c / size
            thresh[ra] = weight[i] + k_thresh / thresh[ra]
    for i in range(a.shape[0]):
        ra = _find(parent, a[i])
        rb = _find(parent, b[i])
        if ra != rb and (size[ra] < seg_min_verts or size[rb] < seg_min_verts):
            _join(parent, rank, size, ra, rb)
    roots = np.empty(num_vertices, dtype=np.int64)
    for v in range(num_vertices):
        roots[v] = _find(parent, v)
    return roots


def relabel_segments(seg_ids: Tensor) -> Tensor:
    """Renumbers segment ids to 0..S-1 in order of first appearance.

    Args:
        seg_ids: (N,) integer segment id per point (e.g. ScanNet's root vertex indices).

    Returns:
        (N,) int64 contiguous ids; point 0 is in segment 0.

    Example:
        >>> relabel_segments(torch.tensor([7, 7, 2, 9, 2])).tolist()
        [0, 0, 1, 2, 1]
    """
    if seg_ids.numel() == 0:
        return seg_ids.to(torch.int64)
    values, inverse = torch.unique(seg_ids, return_inverse=True)  # (S,), (N,)
    position = torch.arange(seg_ids.shape[0], device=seg_ids.device)
    first, _ = scatter_min(position, inverse, values.shape[0], fill=0)  # (S,) first point
    rank = torch.empty_like(first)
    rank[torch.argsort(first)] = torch.arange(first.shape[0], device=first.device)
    return rank[inverse]


def segment_mesh(
    points: Tensor,
    faces: Tensor | None,
    k_thresh: float = 0.05,
    seg_min_verts: int = 20,
    relabel: bool = False,
    tie_order: str = "stable",
) -> Tensor:
    """Felzenszwalb superpoints of a mesh on its vertex normals, as ScanNet's Segmentator.

    See the module docstring for the algorithm and where it may differ from the C++ tool
    (the order of edges of exactly equal weight: ``tie_order``).

    Args:
        points: (N, 3) float32 (like the tool) or float64 mesh vertices, metres.
        faces: (F, 3) integer triangles indexing ``points``.
        k_thresh: Felzenszwalb's k; larger gives bigger segments (ScanNet's files: 0.01;
            OV-MAP: 0.05).
        seg_min_verts: segments smaller than this are merged into a neighbour.
        relabel: False (default, ScanNet-compatible): each vertex gets its segment's root vertex
            index, like ``segIndices``; True: contiguous ids 0..S-1 in order of first appearance.
        tie_order: the order of edges of equal weight: ``"stable"`` keeps face order;
            ``"std_sort"`` is libstdc++'s ``std::sort`` order, the tool's as built with g++.

    Returns:
        (N,) int64 segment id per vertex, on ``points``' device. Vertices without faces are
        segments of their own.

    Raises:
        InputError: no faces, faces out of range, non-finite points, bad parameters.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 5, 5]])
        >>> faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
        >>> segment_mesh(pts, faces, seg_min_verts=1).tolist()  # one flat square + a stray point
        [1, 1, 1, 1, 4]
        >>> segment_mesh(pts, faces, seg_min_verts=1, relabel=True).tolist()
        [0, 0, 0, 0, 1]
    """
    faces = _check_mesh(points, faces)
    if not (isinstance(k_thresh, int | float) and math.isfinite(k_thresh) and k_thresh >= 0):
        raise InputError(f"k_thresh must be a finite number >= 0; got {k_thresh!r}")
    if isinstance(seg_min_verts, bool) or not isinstance(seg_min_verts, int) or seg_min_verts < 0:
        raise InputError(f"seg_min_verts must be an int >= 0; got {seg_min_verts!r}")
    if tie_order not in TIE_ORDERS:
        raise InputError(f"tie_order must be one of {', '.join(TIE_ORDERS)}; got {tie_order!r}")
    p, normals = _normals_np(points, faces)
    face_np = np.ascontiguousarray(faces.detach().cpu().numpy())
    a, b, w = _edges_numba(np.ascontiguousarray(p), face_np, normals)  # (3F,) each
    order = stable_argsort(w) if tie_order == "stable" else std_sort_order(w)
    roots = _felzenszwalb_roots(
        p.shape[0], a[order], b[order], w[order], w.dtype.type(k_thresh), int(seg_min_verts)
    )
    seg = torch.from_numpy(roots).to(points.device)
    return relabel_segments(seg) if relabel else seg


def cloud_normals(points: Tensor, knn: int = 16) -> Tensor:
    """(N, 3) unoriented unit normals of a bare cloud: the direction of least variance of each
    point's ``knn`` nearest neighbours (itself included), float64 PCA.

    Example:
        >>> g = torch.stack(torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij"), -1)
        >>> pts = torch.cat([g.reshape(-1, 2), torch.zeros(25, 1)], 1)
        >>> cloud_normals(pts, 8)[12].abs().tolist()
        [0.0, 0.0, 1.0]
    """
    xyz = points.detach().cpu().to(torch.float64).numpy()
    k = min(int(knn), xyz.shape[0])
    _, nbr = cKDTree(xyz).query(xyz, k=k, workers=-1)  # (N, k), the point itself first
    return torch.from_numpy(_pca_normals(xyz, nbr.reshape(xyz.shape[0], k))).to(points.device)


def _pca_normals(xyz: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """(N, 3) least-variance directions of the neighbourhoods ``nbr`` (N, k) of ``xyz``
    (``_pca_normals_numba``: each point's covariance and its smallest eigenvector)."""
    return _pca_normals_numba(
        np.ascontiguousarray(xyz, dtype=np.float64), np.ascontiguousarray(nbr, dtype=np.int64)
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pca_normals_numba(xyz, nbr):
    """Per point: the 3×3 covariance of its neighbours about their mean, and the unit eigenvector
    of its smallest eigenvalue. The eigenvalue comes from the trigonometric solution of the
    characteristic cubic (Smith 1961); the eigenvector is the longest cross product of two rows
    of ``C - λ I``, as ``numpy.linalg.eigh`` up to sign and rounding. A neighbourhood without
    spread (all points alike) gets (0, 0, 1)."""
    n, k = nbr.shape
    out = np.empty((n, 3))
    for p in range(n):
        mx = my = mz = 0.0
        for t in range(k):
            q = nbr[p, t]
            mx += xyz[q, 0]
            my += xyz[q, 1]
            mz += xyz[q, 2]
        mx /= k
        my /= k
        mz /= k
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for t in range(k):
            q = nbr[p, t]
            dx, dy, dz = xyz[q, 0] - mx, xyz[q, 1] - my, xyz[q, 2] - mz
            a00 += dx * dx
            a01 += dx * dy
            a02 += dx * dz
            a11 += dy * dy
            a12 += dy * dz
            a22 += dz * dz
        scale = a00 + a11 + a22
        if scale <= 0.0:
            out[p, 0], out[p, 1], out[p, 2] = 0.0, 0.0, 1.0
            continue
        a00 /= scale  # scaled to trace 1: the eigenvectors do not change
        a01 /= scale
        a02 /= scale
        a11 /= scale
        a12 /= scale
        a22 /= scale
        q3 = (a00 + a11 + a22) / 3.0
        b00, b11, b22 = a00 - q3, a11 - q3, a22 - q3
        p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
        pp = np.sqrt(p2)
        if pp < 1e-15:  # isotropic: any direction
            out[p, 0], out[p, 1], out[p, 2] = 0.0, 0.0, 1.0
            continue
        det = (
            b00 * (b11 * b22 - a12 * a12)
            - a01 * (a01 * b22 - a12 * a02)
            + a02 * (a01 * a12 - b11 * a02)
        )
        r = det / (2.0 * pp * pp * pp)
        r = min(1.0, max(-1.0, r))
        phi = np.arccos(r) / 3.0
        lam = q3 + 2.0 * pp * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest eigenvalue
        r0x, r0y, r0z = a00 - lam, a01, a02
        r1x, r1y, r1z = a01, a11 - lam, a12
        r2x, r2y, r2z = a02, a12, a22 - lam
        c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
        c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
        c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
        n0 = c0x * c0x + c0y * c0y + c0z * c0z
        n1 = c1x * c1x + c1y * c1y + c1z * c1z
        n2 = c2x * c2x + c2y * c2y + c2z * c2z
        if n0 >= n1 and n0 >= n2:
            vx, vy, vz, nn = c0x, c0y, c0z, n0
        elif n1 >= n2:
            vx, vy, vz, nn = c1x, c1y, c1z, n1
        else:
            vx, vy, vz, nn = c2x, c2y, c2z, n2
        if nn <= 0.0:
            out[p, 0], out[p, 1], out[p, 2] = 0.0, 0.0, 1.0
            continue
        nn = np.sqrt(nn)
        out[p, 0], out[p, 1], out[p, 2] = vx / nn, vy / nn, vz / nn
    return out


@numba.njit(cache=True, nogil=True)
def _listed(nbr, j, i):
    """Whether ``i`` is in ``j``'s neighbour list."""
    for r in range(nbr.shape[1]):
        if nbr[j, r] == i:
            return True
    return False


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cloud_edges(xyz, nbr, normals, oriented, rgb, color_weight):
    """The kNN graph's undirected edges, each pair (a < b) once, sorted by (a, b), and their
    weights (float32): ``1 - |n_a · n_b|``, or with ``oriented`` normals the Segmentator's
    ``1 - n_a · n_b``, squared when ``n_b · normalize(p_b - p_a) > 0``; plus
    ``color_weight · |c_a - c_b| / √3`` with colours ``rgb`` (N, 3) in [0, 1] when > 0.

    A pair comes from a's list when b is in it, else from b's (a in b's list only)."""
    n, k = nbr.shape
    count = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        for t in range(k):
            j = nbr[i, t]
            if j == i:
                continue
            if i < j:
                count[i + 1] += 1
            elif not _listed(nbr, j, i):
                count[j + 1] += 1
    for i in range(n):
        count[i + 1] += count[i]
    m = count[n]
    a = np.empty(m, dtype=np.int64)
    b = np.empty(m, dtype=np.int64)
    fill = count[:n].copy()
    for i in range(n):
        for t in range(k):
            j = nbr[i, t]
            if j == i:
                continue
            if i < j:
                a[fill[i]] = i
                b[fill[i]] = j
                fill[i] += 1
            elif not _listed(nbr, j, i):
                a[fill[j]] = j
                b[fill[j]] = i
                fill[j] += 1
    for i in range(n):  # each row's b ascending (rows are short: insertion sort)
        for x in range(count[i] + 1, count[i + 1]):
            v = b[x]
            y = x - 1
            while y >= count[i] and b[y] > v:
                b[y + 1] = b[y]
                y -= 1
            b[y + 1] = v
    weight = np.empty(m, dtype=np.float32)
    for e in range(m):
        u, v = a[e], b[e]
        dot = normals[u, 0] * normals[v, 0] + normals[u, 1] * normals[v, 1]
        dot = dot + normals[u, 2] * normals[v, 2]
        if not oriented:
            w = 1.0 - abs(dot)
        else:
            dx, dy, dz = xyz[v, 0] - xyz[u, 0], xyz[v, 1] - xyz[u, 1], xyz[v, 2] - xyz[u, 2]
            length = np.sqrt(dx * dx + dy * dy + dz * dz)
            w = 1.0 - dot
            if length > 0:
                d2 = (normals[v, 0] * dx + normals[v, 1] * dy + normals[v, 2] * dz) / length
                if d2 > 0:
                    w = w * w
        if color_weight > 0:
            cr, cg, cb = rgb[u, 0] - rgb[v, 0], rgb[u, 1] - rgb[v, 1], rgb[u, 2] - rgb[v, 2]
            w += color_weight * np.sqrt((cr * cr + cg * cg + cb * cb) / 3.0)
        weight[e] = w
    return a, b, weight


def segment_cloud(
    points: Tensor,
    knn: int = 16,
    k_thresh: float = 0.05,
    seg_min_verts: int = 20,
    relabel: bool = True,
    view_dirs: Tensor | None = None,
    colors: Tensor | None = None,
    color_weight: float = 0.0,
) -> Tensor:
    """Felzenszwalb superpoints of a bare cloud (no mesh): the Segmentator's graph segmentation
    on a k-nearest-neighbour graph with PCA normals (``superpoints=felzenszwalb_cloud``).

    Edges join every point to its ``knn`` nearest neighbours (each pair once). Without
    ``view_dirs`` their weight is ``1 - |n_i · n_j|``: PCA normals have no sign, so there is no
    convexity term. With ``view_dirs`` (a live cloud knows where it was seen from) each normal is
    turned to face its point's sensor, as a scanned mesh's normals face out, and the weight is
    the Segmentator's: ``1 - n_i · n_j``, squared when ``n_j · normalize(p_j - p_i) > 0``
    (convex folds join more readily than concave ones, so a box's faces join each other
    before they join the floor). Edges are sorted stably (ties keep (i, j) order) and merged
    exactly as ``segment_mesh`` merges them (``k_thresh``, ``seg_min_verts``).

    Args:
        points: (N, 3) float cloud, metres.
        knn: neighbours per point, for the normals and the graph (>= 2).
        k_thresh: Felzenszwalb's k.
        seg_min_verts: segments smaller than this are merged into a neighbour.
        relabel: contiguous ids 0..S-1 in order of first appearance (else root point indices).
        view_dirs: (N, 3) direction from each point towards where it was seen from (any
            length; a zero row leaves that normal as PCA gives it); None = unoriented normals.
        colors: (N, 3) uint8 point colours, for ``color_weight``.
        color_weight: adds ``color_weight · |c_i - c_j| / √3`` (colours in [0, 1]) to each
            edge's weight, so a segment stops where the colour changes as well as where the
            surface bends (an object against the wall it stands by); 0 = normals alone, as the
            Segmentator.

    Returns:
        (N,) int64 segment id per point, on ``points``' device.

    Raises:
        InputError: a badly shaped or non-finite cloud, or bad parameters.

    Example:
        >>> g = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij"), -1)
        >>> flat = torch.cat([g.reshape(-1, 2) * 0.02, torch.zeros(36, 1)], 1)
        >>> wall = flat[:, [0, 2, 1]] + torch.tensor([0.0, 0.3, 0.0])  # a second plane, turned
        >>> seg = segment_cloud(torch.cat([flat, wall]), knn=8, seg_min_verts=5)
        >>> len(set(seg[:36].tolist())), len(set(seg[36:].tolist())), seg[0] != seg[36]
        (1, 1, tensor(True))
    """
    if points.ndim != 2 or points.shape[1] != 3 or not bool(torch.isfinite(points).all()):
        raise InputError(f"points must be a finite (N, 3) cloud; got {tuple(points.shape)}")
    if isinstance(knn, bool) or not isinstance(knn, int) or knn < 2:
        raise InputError(f"knn must be an int >= 2; got {knn!r}")
    if not (isinstance(k_thresh, int | float) and math.isfinite(k_thresh) and k_thresh >= 0):
        raise InputError(f"k_thresh must be a finite number >= 0; got {k_thresh!r}")
    if isinstance(seg_min_verts, bool) or not isinstance(seg_min_verts, int) or seg_min_verts < 0:
        raise InputError(f"seg_min_verts must be an int >= 0; got {seg_min_verts!r}")
    n = points.shape[0]
    if n < 2:
        return torch.zeros(n, dtype=torch.int64, device=points.device)
    xyz = points.detach().cpu().to(torch.float64).numpy()
    k = min(knn + 1, n)
    _, nbr = cKDTree(xyz).query(xyz, k=k, workers=-1)  # (N, k), the point itself first
    nbr = nbr.reshape(n, k)
    normals = _pca_normals(xyz, nbr[:, : min(knn, n)])  # as cloud_normals(points, knn)
    if view_dirs is not None:
        if tuple(view_dirs.shape) != (n, 3):
            raise InputError(f"view_dirs must be (N, 3) = ({n}, 3); got {tuple(view_dirs.shape)}")
        view = view_dirs.detach().cpu().to(torch.float64).numpy()
        normals = np.where(((normals * view).sum(1) < 0)[:, None], -normals, normals)
    if not (math.isfinite(color_weight) and color_weight >= 0):
        raise InputError(f"color_weight must be a finite number >= 0; got {color_weight!r}")
    rgb = np.zeros((0, 3))
    if color_weight > 0:
        if colors is None or tuple(colors.shape) != (n, 3):
            got = None if colors is None else tuple(colors.shape)
            raise InputError(f"color_weight > 0 needs (N, 3) = ({n}, 3) colors; got {got}")
        rgb = colors.detach().cpu().to(torch.float64).numpy() / 255.0
    a, b, weight = _cloud_edges(
        xyz,
        np.ascontiguousarray(nbr[:, 1:], dtype=np.int64),
        normals,
        view_dirs is not None,
        rgb,
        float(color_weight),
    )
    order = stable_argsort(weight)
    roots = _felzenszwalb_roots(
        n, a[order], b[order], weight[order], np.float32(k_thresh), int(seg_min_verts)
    )
    seg = torch.from_numpy(roots).to(points.device)
    return relabel_segments(seg) if relabel else seg
