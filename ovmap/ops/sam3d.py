"""SAM3D's merge as released (Pointcept/SegmentAnything3D ``sam3d.py`` and ``util.py``), batched.

SAM3D works on labelled point clouds, not on groups of scene points: each frame's valid-depth
pixels are unprojected with their 2D group id (-1 = no mask) and voxelized at 5 cm; frames are
merged pairwise (2t, 2t+1) level by level by the bidirectional group-overlap relabel
(``relabel_by_overlap``, the release's ``cal_group``); the merged cloud is re-voxelized at each
level; finally every scene point takes the label of its nearest merged point within 0.6 m. The
optional ``ensemble_superpoints`` is the release's ``pcd_ensemble``.

Clouds travel as ``LabelledCloud`` (coordinates + group id per point); a batch of frame clouds
travels packed with CSR offsets (``FrameClouds``). Group ids are int64, -1 = no group.

Point order is part of the algorithm (it breaks ties in the relabel and decides which point
stands for a voxel), so it follows the release: a voxelized cloud lists its voxels in ascending
order of the release's 64-bit FNV hash of the voxel coordinates (``voxel_hash``). Where the
release keeps an arbitrary point per voxel (the first after an unstable ``np.argsort``), we keep
the lowest-index one. Nearest neighbours come from scipy's ``cKDTree`` on the CPU in float64
(the release: pointops' brute-force CUDA kNN in float32); indices return to the input device.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.camera import unproject_depth
from ovmap.ops.scatter import scatter_count, scatter_max, scatter_min
from ovmap.ops.tree import PairwiseTree

_FNV_OFFSET = 14695981039346656037 - 2**64  # the release's uint64 offset basis, as an int64
_FNV_PRIME = 1099511628211
_SIGN_BIT = -(2**63)  # XOR with it makes signed int64 order equal unsigned uint64 order


class LabelledCloud(NamedTuple):
    """A point cloud whose points carry a group id (SAM3D's ``dict(coord=..., group=...)``).

    Attributes:
        coord: (P, 3) float world coordinates, metres.
        group: (P,) int64 group of each point, -1 = none.
    """

    coord: Tensor
    group: Tensor

    @property
    def num_points(self) -> int:
        return int(self.coord.shape[0])


class FrameClouds(NamedTuple):
    """B voxelized frame clouds, packed: frame b's points are ``offset[b]:offset[b + 1]``.

    Attributes:
        coord: (P, 3) float world coordinates of every frame's kept points, metres.
        group: (P,) int64 group id, renumbered 0.. within each frame, -1 = no mask.
        offset: (B + 1,) int64 CSR offsets (Pointcept's ``offset`` with a leading 0).
    """

    coord: Tensor
    group: Tensor
    offset: Tensor

    def cloud(self, b: int) -> LabelledCloud:
        """Frame ``b``'s cloud (views, no copy)."""
        lo, hi = int(self.offset[b]), int(self.offset[b + 1])
        return LabelledCloud(self.coord[lo:hi], self.group[lo:hi])


class Neighbors(NamedTuple):
    """Each query point's nearest reference point.

    Attributes:
        index: (Q,) int64 index into the reference points, -1 where none lies within the bound.
        distance: (Q,) float64 Euclidean distance, metres; inf where ``index`` is -1.
    """

    index: Tensor
    distance: Tensor


class Matches(NamedTuple):
    """Point matches between a source cloud and a reference cloud, sorted by source point.

    Attributes:
        src_idx: (P,) int64 source point, strictly increasing (each source point once at most).
        ref_idx: (P,) int64 its matched reference point.
    """

    src_idx: Tensor
    ref_idx: Tensor


# ----------------------------------------------------------------------------- checks


def _check_coord(name: str, coord: Tensor) -> None:
    if not isinstance(coord, Tensor) or coord.ndim != 2 or coord.shape[1] != 3:
        shape = tuple(coord.shape) if isinstance(coord, Tensor) else type(coord).__name__
        raise InputError(f"{name} must be (P, 3) float coordinates; got {shape}")
    if not coord.is_floating_point():
        raise InputError(f"{name} must be a float tensor; got {coord.dtype}")


def _check_group(name: str, group: Tensor, n: int | None = None) -> None:
    if not isinstance(group, Tensor) or group.ndim != 1:
        shape = tuple(group.shape) if isinstance(group, Tensor) else type(group).__name__
        raise InputError(f"{name} must be (P,) int64 group ids; got {shape}")
    if group.dtype != torch.int64:
        raise InputError(f"{name} must be int64; got {group.dtype}")
    if n is not None and group.shape[0] != n:
        raise InputError(f"{name} must have one id per point ({n}); got {group.shape[0]}")


def _check_cloud(name: str, cloud: LabelledCloud) -> None:
    _check_coord(f"{name}.coord", cloud.coord)
    _check_group(f"{name}.group", cloud.group, cloud.coord.shape[0])


def _check_positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise InputError(f"{name} must be a number > 0; got {value!r}")


def _check_ratio(ratio: float) -> None:
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not 0 < ratio <= 1:
        raise InputError(f"ratio must be a number in (0, 1]; got {ratio!r}")


def _check_min_points(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputError(f"{name} must be an int >= 0; got {value!r}")


# ----------------------------------------------------------------------------- ids


def remove_small_groups(group: Tensor, min_points: int) -> Tensor:
    """Sets the points of groups with fewer than ``min_points`` points to -1 (``remove_small_group``).

    Args:
        group: (P,) int64 group ids, -1 = none.
        min_points: groups under this many points are dropped.

    Returns:
        (P,) int64 ids, the surviving groups keeping their ids.

    Example:
        >>> remove_small_groups(torch.tensor([0, 0, 1, -1, 2, 2]), 2).tolist()
        [0, 0, -1, -1, 2, 2]
    """
    _check_group("group", group)
    _check_min_points("min_points", min_points)
    valid = group >= 0
    if not bool(valid.any()):
        return group.clone()
    size = scatter_count(group[valid], int(group.max()) + 1)  # (G,)
    small = torch.zeros_like(valid)
    small[valid] = size[group[valid]] < min_points
    return group.masked_fill(small, -1)


def renumber_groups(group: Tensor, segment: Tensor | None = None) -> Tensor:
    """Renumbers ids to 0..G-1 keeping their order, -1 stays -1 (the release's ``num_to_natural``).

    Args:
        group: (P,) int64 group ids, any negative id = none.
        segment: optional (P,) int64 segment (e.g. frame) of each point; ids are then renumbered
            within each segment separately.

    Returns:
        (P,) int64 ids in 0..G-1 (per segment), -1 = none.

    Example:
        >>> renumber_groups(torch.tensor([7, -1, 3, 7])).tolist()
        [1, -1, 0, 1]
        >>> renumber_groups(torch.tensor([7, 3, 7, 9]), torch.tensor([0, 0, 1, 1])).tolist()
        [1, 0, 0, 1]
    """
    _check_group("group", group)
    out = torch.full_like(group, -1)
    valid = group >= 0
    if not bool(valid.any()):
        return out
    g = group[valid]
    if segment is None:
        _, rank = torch.unique(g, return_inverse=True)
    else:
        _check_group("segment", segment, group.shape[0])
        span = int(g.max()) + 1
        key = segment[valid] * span + g  # (P',) ordered by (segment, id)
        uniq, inverse = torch.unique(key, return_inverse=True)
        seg_of = torch.div(uniq, span, rounding_mode="floor")  # sorted
        start = torch.searchsorted(seg_of, seg_of)  # first unique id of each one's segment
        rank = inverse - start[inverse]
    out[valid] = rank
    return out


# ----------------------------------------------------------------------------- voxels


def voxel_hash(voxel: Tensor) -> Tensor:
    """The release's 64-bit FNV hash of voxel coordinates (``Voxelize.fnv_hash_vec``).

    Per column: multiply by the FNV prime, then XOR the coordinate — in int64, whose
    wrap-around equals the release's uint64 arithmetic bit for bit.

    Args:
        voxel: (P, D) int64 non-negative voxel coordinates.

    Returns:
        (P,) int64 hash (the release's uint64 value, read as two's complement).

    Example:
        >>> h = voxel_hash(torch.tensor([[0, 0, 0], [1, 2, 3]]))
        >>> [v % 2**64 for v in h.tolist()]
        [15658191375538532279, 15657232601398921515]
    """
    if voxel.ndim != 2 or voxel.dtype != torch.int64:
        raise InputError(f"voxel must be (P, D) int64; got {tuple(voxel.shape)} {voxel.dtype}")
    h = torch.full((voxel.shape[0],), _FNV_OFFSET, dtype=torch.int64, device=voxel.device)
    for j in range(voxel.shape[1]):  # D = 3 columns, not a loop over points
        h = (h * _FNV_PRIME) ^ voxel[:, j]
    return h


def voxelize(coord: Tensor, voxel_size: float, segment: Tensor | None = None) -> Tensor:
    """Keeps one point per voxel, in the release's voxel order (``Voxelize(mode="train")``).

    Voxel coordinates are ``floor(coord / voxel_size)`` (in float64) minus their minimum (per
    segment); voxels are listed in ascending unsigned order of ``voxel_hash`` (points whose
    hashes collide share a voxel, as in the release). Each voxel keeps its lowest-index point;
    the release keeps the first after an unstable argsort, i.e. an arbitrary one.

    Args:
        coord: (P, 3) float coordinates, metres.
        voxel_size: voxel edge, metres.
        segment: optional (P,) int64 segment of each point (e.g. frame in a batch); each segment
            is voxelized on its own and the result lists segment 0's voxels first, then 1's...

    Returns:
        (V,) int64 indices into ``coord`` of the kept points.

    Example:
        >>> pts = torch.tensor([[0.01, 0, 0], [0.02, 0, 0], [0.3, 0, 0]])
        >>> sorted(voxelize(pts, 0.05).tolist())
        [0, 2]
    """
    _check_coord("coord", coord)
    _check_positive("voxel_size", voxel_size)
    n = coord.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=coord.device)
    cell = torch.floor(coord.to(torch.float64) / voxel_size).long()  # (P, 3)
    if segment is None:
        cell = cell - cell.min(dim=0).values
    else:
        _check_group("segment", segment, n)
        num_seg = int(segment.max()) + 1
        big = torch.iinfo(torch.int64).max
        low = torch.full((num_seg, 3), big, dtype=torch.int64, device=coord.device)
        low = low.scatter_reduce(0, segment[:, None].expand(-1, 3), cell, reduce="amin")
        cell = cell - low[segment]
    key = voxel_hash(cell) ^ _SIGN_BIT  # signed order of key = unsigned order of the hash
    order = torch.sort(key, stable=True).indices  # (P,) ties (same voxel) in index order
    if segment is not None:
        order = order[torch.sort(segment[order], stable=True).indices]
    k = key[order]
    first = torch.ones(n, dtype=torch.bool, device=coord.device)
    first[1:] = k[1:] != k[:-1]
    if segment is not None:
        s = segment[order]
        first[1:] |= s[1:] != s[:-1]
    return order[first]


def frame_clouds(
    depth: Tensor, labels: Tensor, K: Tensor, cam_to_world: Tensor, voxel_size: float = 0.05
) -> FrameClouds:
    """Each frame's valid-depth pixels as a voxelized labelled cloud (the release's ``get_pcd``).

    Pixels with depth > 0 are unprojected (row-major order) with the depth intrinsics and pose,
    in float64 as in the release (so the coordinates come out float64 whatever the inputs);
    each carries its mask id minus one (0 = no mask → -1), renumbered 0.. within its frame over
    those pixels; then each frame is voxelized (``voxelize``).

    Args:
        depth: (B, H, W) float32 metres, 0 = invalid.
        labels: (B, H, W) int mask ids on the depth grid, 0 = no mask, 1..M.
        K: (B, 3, 3) or (3, 3) depth intrinsics, pixels.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        voxel_size: voxel edge, metres (SAM3D: 0.05).

    Returns:
        ``FrameClouds`` with B packed float64 clouds (a frame without valid depth gives an
        empty one).

    Example:
        >>> K = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
        >>> depth = torch.tensor([[[1.0, 0.0], [1.0, 1.0]]])
        >>> c = frame_clouds(depth, torch.tensor([[[0, 4], [4, 4]]]), K, torch.eye(4)[None])
        >>> c.offset.tolist(), sorted(c.group.tolist())
        ([0, 3], [-1, 0, 0])
    """
    if depth.ndim != 3:
        raise InputError(f"depth must be (B, H, W); got {tuple(depth.shape)}")
    if labels.shape != depth.shape:
        raise InputError(
            f"labels must be (B, H, W) like depth {tuple(depth.shape)}; got {tuple(labels.shape)}"
        )
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise InputError(f"labels must be integer mask ids; got {labels.dtype}")
    _check_positive("voxel_size", voxel_size)
    b = depth.shape[0]
    f64 = torch.float64  # the release's numpy maths is float64; voxel edges depend on it
    world = unproject_depth(depth.to(f64), K.to(f64), cam_to_world.to(f64))  # (B, H, W, 3)
    valid = depth > 0
    frame = valid.nonzero()[:, 0]  # (P,) frame of each valid pixel, row-major within a frame
    coord = world[valid]  # (P, 3)
    group = renumber_groups(labels[valid].long() - 1, segment=frame)  # (P,)
    keep = voxelize(coord, voxel_size, segment=frame)  # (V,) frame by frame
    count = scatter_count(frame[keep], b)  # (B,)
    offset = torch.zeros(b + 1, dtype=torch.int64, device=depth.device)
    offset[1:] = torch.cumsum(count, 0)
    return FrameClouds(coord[keep], group[keep], offset)


# ----------------------------------------------------------------------------- neighbours


def nearest_neighbors(query: Tensor, ref: Tensor, max_distance: float = float("inf")) -> Neighbors:
    """Each query point's nearest reference point within ``max_distance`` (inclusive).

    Uses scipy's ``cKDTree`` on the CPU in float64 (one path for every device, so a CUDA run
    equals a CPU run); results come back on ``query``'s device. Equidistant reference points:
    the KD-tree returns one of them (pointops' brute force returns the lowest index).

    Args:
        query: (Q, 3) float points, metres.
        ref: (R, 3) float points, metres.
        max_distance: farthest neighbour searched, metres.

    Returns:
        ``Neighbors`` with ``index`` (Q,) int64 (-1 = none within the bound) and ``distance``.

    Example:
        >>> nb = nearest_neighbors(torch.tensor([[0.0, 0, 0], [5, 0, 0]]),
        ...                        torch.tensor([[1.0, 0, 0], [0.1, 0, 0]]), max_distance=1.0)
        >>> nb.index.tolist(), [round(d, 2) for d in nb.distance.tolist()]
        ([1, -1], [0.1, inf])
    """
    from scipy.spatial import cKDTree

    _check_coord("query", query)
    _check_coord("ref", ref)
    device = query.device
    q = query.detach().cpu().to(torch.float64).numpy()
    if ref.shape[0] == 0 or q.shape[0] == 0:
        index = np.full(q.shape[0], -1, dtype=np.int64)
        dist = np.full(q.shape[0], np.inf)
    else:
        tree = cKDTree(ref.detach().cpu().to(torch.float64).numpy())
        # The tree's bound is exclusive: widen it a hair, then apply the exact test here.
        bound = max_distance * (1 + 1e-9) + 1e-12 if np.isfinite(max_distance) else np.inf
        dist, index = tree.query(q, k=1, distance_upper_bound=bound)
        found = dist <= max_distance
        index = np.where(found, index, -1).astype(np.int64)
        dist = np.where(found, dist, np.inf)
    return Neighbors(
        torch.from_numpy(index).to(device), torch.from_numpy(np.asarray(dist)).to(device)
    )


def match_points(src: Tensor, ref: Tensor, radius: float) -> Matches:
    """Each source point matched to its nearest reference point closer than ``radius``.

    The release's ``get_matching_indices(pcd_src, pcd_ref, radius)``: 1-NN, kept when the
    distance is strictly below ``radius``.

    Args:
        src: (S, 3) float source points, metres.
        ref: (R, 3) float reference points, metres.
        radius: metres (SAM3D: 1.5 × voxel size).

    Returns:
        ``Matches`` sorted by source point.

    Example:
        >>> m = match_points(torch.tensor([[0.0, 0, 0], [1, 0, 0]]), torch.tensor([[0.05, 0, 0]]), 0.1)
        >>> m.src_idx.tolist(), m.ref_idx.tolist()
        ([0], [0])
    """
    _check_positive("radius", radius)
    nb = nearest_neighbors(src, ref, radius)
    hit = (nb.index >= 0) & (nb.distance < radius)
    src_idx = hit.nonzero()[:, 0]
    return Matches(src_idx, nb.index[src_idx])


# ----------------------------------------------------------------------------- relabel


def relabel_by_overlap(
    ref_group: Tensor, src_group: Tensor, matches: Matches, ratio: float = 0.5
) -> Tensor:
    """The source cloud's new group ids after one direction of SAM3D's merge (``cal_group``).

    1. Source ids are shifted past the reference's largest id (``ref_group.max() + 1``); group
       sizes are counted on both clouds now.
    2. A source point with id -1 takes its match's reference id (possibly -1) and casts no vote.
    3. Every other matched pair whose reference point has a group votes (source group, reference
       group). For each source group the reference group with the most votes wins — ties go to
       the one whose first vote comes earliest in source point order — and when
       votes / min(|reference group|, |source group|) >= ``ratio`` the whole source group takes
       the reference id (many source groups may take the same one).

    Args:
        ref_group: (R,) int64 reference ids, -1 = none.
        src_group: (S,) int64 source ids, -1 = none.
        matches: source → reference point matches (``match_points``), sorted by source point.
        ratio: overlap threshold (SAM3D: 0.5).

    Returns:
        (S,) int64 new source ids: reference ids where merged or filled, shifted source ids
        elsewhere, -1 where unlabelled and unmatched (ids are not renumbered).

    Example:
        >>> m = Matches(torch.tensor([0, 1, 2]), torch.tensor([0, 0, 1]))
        >>> relabel_by_overlap(torch.tensor([0, 1]), torch.tensor([0, 0, -1, 1]), m).tolist()
        [0, 0, 1, 3]
    """
    _check_group("ref_group", ref_group)
    _check_group("src_group", src_group)
    _check_ratio(ratio)
    src_idx, ref_idx = matches
    if src_idx.shape != ref_idx.shape or src_idx.ndim != 1:
        raise InputError("matches.src_idx and matches.ref_idx must be (P,) of one length")
    shift = int(ref_group.max()) + 1 if ref_group.numel() else 0
    src = torch.where(src_group >= 0, src_group + shift, -1)  # (S,) ids > every reference id
    num_ids = max(shift, int(src.max()) + 1 if src.numel() else 0)
    ref_size = scatter_count(ref_group[ref_group >= 0], num_ids)  # (num_ids,)
    src_size = scatter_count(src[src >= 0], num_ids)
    a, b = src[src_idx], ref_group[ref_idx]  # (P,) source and reference id of each pair
    out = src.clone()
    fill = a < 0
    out[src_idx[fill]] = b[fill]
    vote = (a >= 0) & (b >= 0)
    if not bool(vote.any()):
        return out
    pos = vote.nonzero()[:, 0]  # position of each vote in source point order
    a, b = a[vote], b[vote]
    uniq, inverse = torch.unique(a * shift + b, return_inverse=True)  # (U,) (a, b) pairs
    count = scatter_count(inverse, uniq.shape[0])  # (U,)
    first, _ = scatter_min(pos, inverse, uniq.shape[0], fill=pos.shape[0] + int(src_idx.numel()))
    pa = torch.div(uniq, shift, rounding_mode="floor")
    pb = uniq - pa * shift
    best, _ = scatter_max(count, pa, num_ids, fill=0)  # (num_ids,) most votes per source group
    top = count == best[pa]
    big = int(src_idx.numel()) + 1
    earliest, _ = scatter_min(torch.where(top, first, big), pa, num_ids, fill=big)
    win = top & (first == earliest[pa])  # one pair per source group (first votes differ)
    pa, pb, count = pa[win], pb[win], count[win]
    denom = torch.minimum(ref_size[pb], src_size[pa])
    take = count.to(torch.float64) / denom.to(torch.float64) >= ratio
    target = torch.arange(num_ids, device=src.device)
    target[pa[take]] = pb[take]
    labelled = src >= 0
    out[labelled] = target[src[labelled]]
    return out


# ----------------------------------------------------------------------------- the tree


def merge_cloud_pair(
    cloud0: LabelledCloud,
    cloud1: LabelledCloud,
    voxel_size: float = 0.05,
    match_radius: float = 1.5,
    ratio: float = 0.5,
    min_group_points: int = 50,
) -> LabelledCloud:
    """Merges two labelled clouds as SAM3D's ``cal_2_scenes`` does.

    Both clouds lose their groups under ``min_group_points``; cloud 1 is relabelled against
    cloud 0 (``relabel_by_overlap``), then cloud 0 against cloud 1's new ids (so merges chain);
    the clouds are concatenated (cloud 0 first), ids renumbered, and the result re-voxelized.

    Args:
        cloud0: the left (earlier) node.
        cloud1: the right node.
        voxel_size: metres (SAM3D: 0.05).
        match_radius: match distance in voxels (SAM3D: 1.5).
        ratio: overlap threshold (SAM3D: 0.5).
        min_group_points: groups under this many points become -1 first (SAM3D: 50).

    Returns:
        The merged ``LabelledCloud``, ids 0..G-1.

    Example:
        >>> c0 = LabelledCloud(torch.tensor([[0.0, 0, 0], [1.0, 0, 0]]), torch.tensor([0, 1]))
        >>> c1 = LabelledCloud(torch.tensor([[0.0, 0, 0.01], [2.0, 0, 0]]), torch.tensor([-1, 0]))
        >>> m = merge_cloud_pair(c0, c1, voxel_size=0.05, min_group_points=1)
        >>> sorted(zip(m.coord[:, 0].tolist(), m.group.tolist()))
        [(0.0, 0), (1.0, 2), (2.0, 1)]
    """
    _check_cloud("cloud0", cloud0)
    _check_cloud("cloud1", cloud1)
    _check_positive("voxel_size", voxel_size)
    _check_positive("match_radius", match_radius)
    g0 = remove_small_groups(cloud0.group, min_group_points)
    g1 = remove_small_groups(cloud1.group, min_group_points)
    radius = match_radius * voxel_size
    new1 = relabel_by_overlap(g0, g1, match_points(cloud1.coord, cloud0.coord, radius), ratio)
    new0 = relabel_by_overlap(new1, g0, match_points(cloud0.coord, cloud1.coord, radius), ratio)
    coord = torch.cat([cloud0.coord, cloud1.coord.to(cloud0.coord.dtype)])
    group = renumber_groups(torch.cat([new0, new1]))
    keep = voxelize(coord, voxel_size)
    return LabelledCloud(coord[keep], group[keep])


class CloudTreeMerger:
    """SAM3D's tree (the release's ``seg_pcd``), streamed: frame clouds merged pairwise
    (2t, 2t+1) level by level until one is left (``ovmap.ops.tree.PairwiseTree``, which holds
    O(log T) nodes and proves the streaming pairing is the level-by-level one).

    An odd last node passes up a level unchanged and unfiltered in the release; here it is
    filtered (in ``merge_cloud_pair``) when it is finally paired, and the small-group filter is
    idempotent, so the two give identical clouds.

    Args:
        voxel_size, match_radius, ratio, min_group_points: see ``merge_cloud_pair``.

    Example:
        >>> m = CloudTreeMerger(min_group_points=1)
        >>> for x in range(3):
        ...     m.push(LabelledCloud(torch.tensor([[float(x), 0, 0]]), torch.tensor([0])))
        >>> m.num_nodes, sorted(m.finish().group.tolist())
        (2, [0, 1, 2])
    """

    def __init__(
        self,
        voxel_size: float = 0.05,
        match_radius: float = 1.5,
        ratio: float = 0.5,
        min_group_points: int = 50,
    ):
        _check_positive("voxel_size", voxel_size)
        _check_positive("match_radius", match_radius)
        _check_ratio(ratio)
        _check_min_points("min_group_points", min_group_points)
        self.args = (voxel_size, match_radius, ratio, min_group_points)
        self._tree: PairwiseTree[LabelledCloud] = PairwiseTree(self._merge)

    def _merge(self, left: LabelledCloud, right: LabelledCloud) -> LabelledCloud:
        return merge_cloud_pair(left, right, *self.args)

    @property
    def num_clouds(self) -> int:
        """Clouds pushed since the last ``finish``."""
        return self._tree.num_leaves

    @property
    def num_nodes(self) -> int:
        """Nodes held now (<= log2(T) + 1)."""
        return self._tree.num_nodes

    def push(self, cloud: LabelledCloud) -> None:
        """Adds the next frame's cloud (frames in order; leave out empty clouds, as the release
        does, so the pairing is the release's)."""
        _check_cloud(f"cloud {self.num_clouds}", cloud)
        self._tree.push(cloud)

    def current(self) -> LabelledCloud:
        """The merged cloud of the clouds pushed so far (before the final small-group removal),
        leaving the stream open."""
        if not self._tree.num_nodes:
            raise InputError("CloudTreeMerger: no cloud was pushed")
        return self._tree.fold()

    def finish(self) -> LabelledCloud:
        """The scene's merged cloud, before the final small-group removal; resets the merger."""
        out = self.current()
        self._tree.clear()
        return out


# ----------------------------------------------------------------------------- the scene


def transfer_labels(points: Tensor, cloud: LabelledCloud, max_distance: float = 0.6) -> Tensor:
    """Every scene point takes the group of its nearest cloud point within ``max_distance``.

    The end of the release's ``seg_pcd``: 1-NN, -1 where the distance exceeds the bound, ids
    renumbered (groups no scene point took vanish).

    Args:
        points: (N, 3) float scene points, metres.
        cloud: the merged cloud (small groups already removed).
        max_distance: metres (SAM3D: 0.6).

    Returns:
        (N,) int64 group per scene point, 0..G-1, -1 = none.

    Example:
        >>> cloud = LabelledCloud(torch.tensor([[0.0, 0, 0], [1, 0, 0]]), torch.tensor([4, 2]))
        >>> transfer_labels(torch.tensor([[0.1, 0, 0], [0.9, 0, 0], [3, 0, 0]]), cloud).tolist()
        [1, 0, -1]
    """
    _check_coord("points", points)
    _check_cloud("cloud", cloud)
    _check_positive("max_distance", max_distance)
    nb = nearest_neighbors(points, cloud.coord, max_distance)
    found = nb.index >= 0
    group = torch.where(found, cloud.group[nb.index.clamp_min(0)], -1)  # (N,)
    return renumber_groups(group)


def ensemble_superpoints(
    group: Tensor, superpoint: Tensor, min_points: int = 20, ratio: float = 0.5
) -> Tensor:
    """SAM3D's optional superpoint ensemble (the release's ``pcd_ensemble``).

    The scene labels lose groups under ``min_points`` and are renumbered; then every superpoint
    is relabelled to the group it overlaps most when overlap / min(|group|, |superpoint|) >=
    ``ratio`` (ties: the group met first in point order), else it stays an instance of its own.
    This is ``relabel_by_overlap`` with the labels as reference and each point matched to
    itself; every point ends in an instance.

    Args:
        group: (N,) int64 SAM3D group per scene point, -1 = none.
        superpoint: (N,) int64 superpoint per scene point (>= 0).
        min_points: SAM3D groups under this many points are dropped first (SAM3D: 20).
        ratio: overlap threshold (SAM3D: 0.5).

    Returns:
        (N,) int64 instance per point, renumbered 0..K-1 (the release leaves the shifted ids).

    Example:
        >>> g = torch.tensor([0, 0, 0, -1, -1, -1])
        >>> renumbered = ensemble_superpoints(g, torch.tensor([0, 0, 1, 1, 2, 2]), min_points=1)
        >>> renumbered.tolist()
        [0, 0, 0, 0, 1, 1]
    """
    _check_group("group", group)
    _check_group("superpoint", superpoint, group.shape[0])
    _check_min_points("min_points", min_points)
    if superpoint.numel() and int(superpoint.min()) < 0:
        raise InputError("superpoint ids must be >= 0")
    ref = renumber_groups(remove_small_groups(group, min_points))
    every = torch.arange(group.shape[0], device=group.device)
    return renumber_groups(relabel_by_overlap(ref, superpoint, Matches(every, every), ratio))
