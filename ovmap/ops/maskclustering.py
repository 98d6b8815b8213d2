"""MaskClustering as released (Yan et al., CVPR 2024; ``PKU-EPIC/MaskClustering``): its own
back-projection of every 2D mask onto the scene points, and its post-processing.

Written from reading the release (``utils/mask_backprojection.py``, ``graph/construction.py``,
``utils/post_process.py``, ``utils/geometry.py``); the mask graph and its iterative clustering
between these two steps are ``ovmap.ops.consensus``. The release's constants are this module's
defaults (its ScanNet config and the values hard-coded in its files):

1. **Back-projection** (``mask_points``, ``claim_scene_points``). A frame's pixels with depth in
   (0, ``DEPTH_TRUNC``) become points in float64 (``(u − cx) · z / fx``, pixel centres at
   integers, then the camera-to-world pose: Open3D's ``create_from_depth_image``). Per mask, in
   ascending id: fewer than ``FEW_POINTS`` points drop it; the points are voxel down-sampled
   (``VOXEL`` = 3 cm, the mean of each voxel, Open3D's grid anchored half a voxel below the
   points' minimum) and denoised (DBSCAN with ``DENOISE_EPS`` / ``DENOISE_MIN`` in Open3D's
   cluster order; every label, noise included, holding less than ``DENOISE_SHARE`` of the points
   dropped; then Open3D's statistical outlier removal, 20 neighbours, 2 σ); fewer than
   ``FEW_POINTS`` left drop it. Each remaining point claims the first ``BALL_K`` scene points, by
   scene index, strictly within ``RADIUS`` (float32, pytorch3d's ``ball_query``) among those
   strictly inside the mask points' bounding box (the release's crop, not widened); a mask whose
   points claim something for less than ``COVERAGE`` of them is dropped.
2. **Post-processing** (``split_and_filter``, ``remove_contained``). A cluster of fewer than
   ``MIN_MASKS`` masks is dropped. Its points (the union of its masks' claims) are split by
   DBSCAN (``POST_EPS`` / ``POST_MIN``, Open3D's cluster order; the noise points are a piece of
   their own, first); each mask goes to the piece holding most of its claims (the earlier on a
   tie) with that share of the piece as its coverage; a piece's point is kept when the frames of
   the piece's masks that claimed it, over the cluster's observer frames that claimed it with
   any mask, exceed ``POINT_FILTER`` (OVIR-3D's detection ratio); a piece with no point kept or
   fewer than ``MIN_MASKS`` masks is dropped. Then an object more than ``OVERLAP`` inside
   another whose bounding box meets its own is dropped (the earlier of two, each checked against
   every later one). Every object scores 1.0.

Where this departs from the release (``docs/fidelity.md``, the MaskClustering table): the voxel
down-sample lists its voxels in sorted order (Open3D's in hash-map order) and the DBSCANs are
``ovmap.ops.dbscan_numba`` with Open3D's border rule (radius compared with ``<=``, Open3D's
``<``); a cluster's points are in ascending scene order (the release's in Python set order).
These change only which cluster a DBSCAN border point or a tied mask goes to.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numba
import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.dbscan_numba import cell_grid, dbscan_pieces
from ovmap.ops.dense_cloud import statistical_inliers
from ovmap.ops.lift import unproject_like_release

DEPTH_TRUNC = 20.0
"""Depth at or beyond which a pixel is left out, metres (``DEPTH_TRUNC``)."""
FEW_POINTS = 25
"""Fewest points a mask may keep, before and after down-sampling (``FEW_POINTS_THRESHOLD``)."""
VOXEL = 0.03
"""Voxel edge of a mask's down-sampling, metres (``DISTANCE_THRESHOLD``)."""
RADIUS = 0.03
"""Ball-query radius, metres (``DISTANCE_THRESHOLD``)."""
BALL_K = 20
"""Scene points one mask point claims at most (pytorch3d ``ball_query``'s K)."""
COVERAGE = 0.3
"""Share of a mask's points that must claim a scene point (``COVERAGE_THRESHOLD``)."""
DENOISE_EPS, DENOISE_MIN, DENOISE_SHARE = 0.04, 4, 0.2
"""A mask's denoising DBSCAN and the share a label needs to stay (``utils/geometry.py``)."""
SOR_NEIGHBOURS, SOR_STD = 20, 2.0
"""A mask's statistical outlier removal (``utils/geometry.py``)."""
POST_EPS, POST_MIN = 0.1, 4
"""The post-processing DBSCAN (``DBSCAN_THRESHOLD``, ``min_points``)."""
MIN_MASKS = 2
"""Fewest masks a cluster and a piece may hold."""
POINT_FILTER = 0.5
"""Detection ratio a point must exceed (``point_filter_threshold``)."""
OVERLAP = 0.8
"""Share of an object inside another that drops it (``overlapping_ratio``)."""


def dbscan_open3d(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """(N,) int64 labels as Open3D's ``cluster_dbscan(eps, min_points)`` gives them: clusters
    0, 1, ... in the order of their lowest core point, a border point in the first cluster that
    reaches it, -1 = noise.

    Example:
        >>> pts = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [5.0, 0, 0]])
        >>> dbscan_open3d(pts, 0.06, 2).tolist()
        [0, 0, 0, -1]
    """
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    xyz = np.ascontiguousarray(points, dtype=np.float64)
    piece = dbscan_pieces(xyz, np.zeros(n, np.int64), float(eps), int(min_points), True)
    roots, label = np.unique(piece, return_inverse=True)  # ascending root = Open3D's order
    label = label.reshape(-1).astype(np.int64)
    return label - 1 if roots[0] < 0 else label


def voxel_downsample(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """(V, 3) float64 means of the points in each voxel of Open3D's ``voxel_down_sample`` grid
    (cell index ``floor((p − (min − voxel / 2)) / voxel)``), voxels in sorted (x, y, z) order.

    Example:
        >>> voxel_downsample(np.array([[0.0, 0, 0], [0.01, 0, 0], [0.5, 0, 0]]), 0.03).tolist()
        [[0.005, 0.0, 0.0], [0.5, 0.0, 0.0]]
    """
    low = points.min(0) - voxel * 0.5
    cell = np.floor((points - low) / voxel).astype(np.int64)  # (N, 3), each >= 0
    dims = cell.max(0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]  # (x, y, z) order
    order = np.argsort(key, kind="stable")
    sk = key[order]
    start = np.ones(sk.shape[0], dtype=bool)
    start[1:] = sk[1:] != sk[:-1]
    inverse = np.empty(key.shape[0], dtype=np.int64)
    inverse[order] = np.cumsum(start) - 1
    v = int(start.sum())
    count = np.bincount(inverse, minlength=v).astype(np.float64)
    return np.stack([np.bincount(inverse, points[:, a], v) / count for a in range(3)], 1)


def denoise(
    points: np.ndarray,
    eps: float = DENOISE_EPS,
    min_points: int = DENOISE_MIN,
    share: float = DENOISE_SHARE,
    sor_neighbours: int = SOR_NEIGHBOURS,
    sor_std: float = SOR_STD,
) -> np.ndarray:
    """A mask's points less its DBSCAN labels (noise included) under ``share`` of the points,
    then less Open3D's statistical outliers (``utils/geometry.py``'s ``denoise``)."""
    if points.shape[0] == 0:
        return points
    label = dbscan_open3d(points, eps, min_points) + 1  # noise = 0, a label like the others
    count = np.bincount(label)
    points = points[count[label] >= share * points.shape[0]]
    if points.shape[0] == 0:
        return points
    keep = statistical_inliers(torch.from_numpy(points), sor_neighbours, sor_std).numpy()
    return points[keep]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _claims(scene, order, starts, ckeys, low, dims, cell_size, query, box_lo, box_hi, r2, k):
    """The scene points the ``query`` points claim (ascending) and how many query points claim
    one: each takes the first ``k`` scene points by index with float32 squared distance < r2
    strictly inside (box_lo, box_hi)."""
    n = scene.shape[0]
    taken = np.zeros(n, np.bool_)
    out = np.empty(0, np.int64)
    hits = np.empty(64, np.int64)
    claimed = np.empty(n, np.int64)
    nclaimed = 0
    covered = 0
    nc = ckeys.shape[0]
    for i in range(query.shape[0]):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        # the query's cell, shifted by the grid's margin of one cell (dbscan_numba._grid)
        cx = int(np.floor((np.float64(qx) - low[0]) / cell_size)) + 1
        cy = int(np.floor((np.float64(qy) - low[1]) / cell_size)) + 1
        cz = int(np.floor((np.float64(qz) - low[2]) / cell_size)) + 1
        nh = 0
        for x in range(cx - 1, cx + 2):
            for y in range(cy - 1, cy + 2):
                for z in range(cz - 1, cz + 2):
                    if x < 0 or y < 0 or z < 0 or x >= dims[0] or y >= dims[1] or z >= dims[2]:
                        continue
                    key = (x * dims[1] + y) * dims[2] + z
                    c = np.searchsorted(ckeys, key)
                    if c >= nc or ckeys[c] != key:
                        continue
                    for w in range(starts[c], starts[c + 1]):
                        j = order[w]
                        px, py, pz = scene[j, 0], scene[j, 1], scene[j, 2]
                        if not (box_lo[0] < px < box_hi[0]):
                            continue
                        if not (box_lo[1] < py < box_hi[1] and box_lo[2] < pz < box_hi[2]):
                            continue
                        dx, dy, dz = qx - px, qy - py, qz - pz
                        d2 = dx * dx
                        d2 += dy * dy
                        d2 += dz * dz
                        if d2 < r2:
                            if nh == hits.shape[0]:
                                grown = np.empty(2 * nh, np.int64)
                                grown[:nh] = hits
                                hits = grown
                            hits[nh] = j
                            nh += 1
        if nh == 0:
            continue
        covered += 1
        first = np.sort(hits[:nh])[:k]  # the release's ball query keeps the first k by index
        for j in first:
            if not taken[j]:
                taken[j] = True
                claimed[nclaimed] = j
                nclaimed += 1
    out = np.sort(claimed[:nclaimed])
    return out, covered


class SceneGrid(NamedTuple):
    """The scene points (float32, as the release's ball query holds them) bucketed by cell."""

    points: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    keys: np.ndarray
    low: np.ndarray
    dims: np.ndarray
    cell: float


def scene_grid(points: Tensor, radius: float = RADIUS) -> SceneGrid:
    """The ball query's grid of the (N, 3) scene points (cells of ``radius``)."""
    xyz = np.ascontiguousarray(points.detach().cpu().numpy().astype(np.float32))
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] == 0:
        raise InputError(f"MaskClustering needs (N, 3) scene points, N > 0; got {xyz.shape}")
    xyz64 = xyz.astype(np.float64)
    instance = np.zeros(xyz.shape[0], np.int64)
    order, starts, keys, _, _, low, dims = cell_grid(xyz64, instance, float(radius), 1)
    return SceneGrid(xyz, order, starts, keys, low, dims, float(radius))


def claim_scene_points(
    grid: SceneGrid, mask_xyz: np.ndarray, radius: float = RADIUS, k: int = BALL_K
) -> tuple[np.ndarray, float]:
    """(ascending scene ids the mask's points claim, the share of its points claiming one):
    the release's strict bounding-box crop and first-``k`` ball query (float32).

    Example:
        >>> g = scene_grid(torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.5, 0.5, 0.5]]))
        >>> ids, cover = claim_scene_points(g, np.array([[-0.01, -0.01, -0.01], [0.02, 0.01, 0.01]]))
        >>> ids.tolist(), cover
        ([0, 1], 1.0)
    """
    q = np.ascontiguousarray(mask_xyz.astype(np.float32))
    r = np.float32(radius)
    ids, covered = _claims(
        grid.points,
        grid.order,
        grid.starts,
        grid.keys,
        grid.low,
        grid.dims,
        grid.cell,
        q,
        q.min(0),
        q.max(0),
        r * r,
        int(k),
    )
    return ids, covered / max(q.shape[0], 1)


class FrameClaims(NamedTuple):
    """One frame's surviving masks: their 2D ids (ascending) and claimed scene points."""

    mask_ids: list[int]
    points: list[np.ndarray]
    coverage: list[float]


def frame_claims(
    grid: SceneGrid,
    labels: Tensor,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    depth_scale: float | None = 1000.0,
    depth_trunc: float = DEPTH_TRUNC,
    few_points: int = FEW_POINTS,
    voxel: float = VOXEL,
    radius: float = RADIUS,
    coverage: float = COVERAGE,
) -> FrameClaims:
    """Step 1 of the module doc for one frame (``turn_mask_to_point``).

    Args:
        grid: ``scene_grid`` of the scene points.
        labels: (H, W) int mask ids on the depth grid, 0 = none.
        depth: (H, W) float metres, 0 = invalid.
        K: (3, 3) depth intrinsics; cam_to_world: (4, 4).
        depth_scale: the depth re-read as ``round(d · scale) / scale`` in float64 (the
            release's uint16 PNG / 1000.0); None = as given.
    """
    pose = cam_to_world.detach().cpu().to(torch.float64)
    if not bool(torch.isfinite(pose).all()):  # the release skips a frame with an inf pose
        return FrameClaims([], [], [])
    d = depth[None].clone()
    d[d >= depth_trunc] = 0
    xyz, _, v, u, _ = unproject_like_release(d, K, cam_to_world[None], depth_scale)
    lab = labels.detach().cpu().numpy()[v, u]  # (P,) mask id of each valid pixel, raster order
    order = np.argsort(lab, kind="stable")
    lab_sorted = lab[order]
    ids = np.unique(lab_sorted)
    bounds = np.searchsorted(lab_sorted, np.concatenate([ids, [np.iinfo(lab.dtype).max]]))
    out = FrameClaims([], [], [])
    for i, m in enumerate(ids.tolist()):
        if m == 0:
            continue
        pts = xyz[order[bounds[i] : bounds[i + 1]]]
        if pts.shape[0] < few_points:
            continue
        pts = denoise(voxel_downsample(pts, voxel))
        if pts.shape[0] < few_points:
            continue
        claimed, share = claim_scene_points(grid, pts, radius)
        if share < coverage:
            continue
        out.mask_ids.append(int(m))
        out.points.append(claimed)
        out.coverage.append(share)
    return out


class MCObject(NamedTuple):
    """One post-processed object: its kept scene points (ascending), bounding box of its
    unfiltered piece, and its masks as (mask index, coverage of the piece)."""

    points: np.ndarray
    box: np.ndarray
    masks: list[tuple[int, float]]


def split_and_filter(
    node_masks: np.ndarray,
    node_frames: np.ndarray,
    mask_points: Sequence[np.ndarray],
    mask_frame: np.ndarray,
    seen: np.ndarray,
    seen_frames: np.ndarray,
    scene_xyz: np.ndarray,
    point_filter: float = POINT_FILTER,
    eps: float = POST_EPS,
    min_points: int = POST_MIN,
    min_masks: int = MIN_MASKS,
) -> list[MCObject]:
    """One cluster's objects (``post_process``'s DBSCAN split and ``filter_point``).

    Args:
        node_masks: (m,) the cluster's mask indices (into ``mask_points``), in its order.
        node_frames: (f,) the cluster's observer frames (ascending frame positions).
        mask_points: every mask's claimed scene ids (ascending).
        mask_frame: (M,) frame position of each mask.
        seen: (E,) scene ids claimed in some frame, sorted by (frame, id), with ``seen_frames``
            (E,) their frames: the release's ``point_frame_matrix``.
        scene_xyz: (N, 3) float64 scene points.
    """
    if len(node_masks) < min_masks:
        return []
    ids = np.unique(np.concatenate([mask_points[m] for m in node_masks]))
    label = dbscan_open3d(scene_xyz[ids], eps, min_points) + 1  # noise = piece 0
    present = np.unique(label)
    pieces = [ids[label == p] for p in present]  # noise first, then clusters
    # appear_video: per point, the cluster's observer frames that claimed it with any mask
    sel = seen[np.isin(seen_frames, node_frames)]
    sel = sel[np.isin(sel, ids)]
    video = np.bincount(np.searchsorted(ids, sel), minlength=ids.shape[0])  # (n,)
    column = {int(f): c for c, f in enumerate(node_frames.tolist())}
    appear = [np.zeros((p.shape[0], len(node_frames)), dtype=bool) for p in pieces]
    assigned: list[list[tuple[int, float]]] = [[] for _ in pieces]
    for m in node_masks.tolist():
        c = column.get(int(mask_frame[m]))
        best, best_hit = -1, 0
        for i, piece in enumerate(pieces):
            hit = np.isin(piece, mask_points[m], assume_unique=True)
            if c is not None:
                appear[i][hit, c] = True
            count = int(hit.sum())
            if count > best_hit:
                best, best_hit = i, count
        if best >= 0:
            assigned[best].append((m, best_hit / pieces[best].shape[0]))
    objects = []
    for i, piece in enumerate(pieces):
        ratio = appear[i].sum(1) / (video[np.searchsorted(ids, piece)] + 1e-6)
        kept = piece[ratio > point_filter]
        if kept.shape[0] == 0 or len(assigned[i]) < min_masks:
            continue
        xyz = scene_xyz[piece]
        objects.append(MCObject(kept, np.stack([xyz.min(0), xyz.max(0)]), assigned[i]))
    return objects


def remove_contained(objects: Sequence[MCObject], overlap: float = OVERLAP) -> list[int]:
    """The indices of the objects ``merge_overlapping_objects`` keeps: for i in order and every
    later j whose boxes meet (touching counts), i is dropped when more than ``overlap`` of it
    lies in j, else j when more than ``overlap`` of j lies in i (i, once dropped, goes on
    dropping later ones).

    Example:
        >>> box = np.array([[0.0, 0, 0], [1, 1, 1]])
        >>> objs = [MCObject(np.arange(20), box, []), MCObject(np.arange(9), box, [])]
        >>> remove_contained(objs)  # the second lies 100 % inside the first
        [0]
        >>> remove_contained([MCObject(np.arange(10), box, []), objs[1]])  # the first 90 % in it
        [1]
    """
    n = len(objects)
    invalid = np.zeros(n, dtype=bool)
    for i in range(n):
        if invalid[i]:
            continue
        a = objects[i]
        for j in range(i + 1, n):
            if invalid[j]:
                continue
            b = objects[j]
            if (a.box[0] > b.box[1]).any() or (b.box[0] > a.box[1]).any():
                continue
            inter = np.intersect1d(a.points, b.points, assume_unique=True).shape[0]
            if inter / a.points.shape[0] > overlap:
                invalid[i] = True
            elif inter / b.points.shape[0] > overlap:
                invalid[j] = True
    return np.nonzero(~invalid)[0].tolist()
