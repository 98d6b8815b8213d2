"""Lifting 2D masks onto the scene cloud: per-frame 3D masks as packed (point, mask) pairs.

Two lifts give the same ``LiftedMasks``: ``lift_masks_by_projection`` projects the cloud into
each frame (a depth-consistency test), ``lift_masks_by_unprojection`` unprojects each frame's
valid-depth pixels (the paper, Sec. III-A) and attaches every scene point to its nearest pixel
point within a radius (the released code), optionally after the released per-frame cleanup
(``voxelize_frame_cloud``, ``smooth_frame_labels``, ``filter_frame_masks``). Neighbour searches
run on the CPU (scipy's cKDTree, float64); results come back on the inputs' device.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Literal, NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.camera import points_near_frustum, project_to_cameras, unproject_depth
from ovmap.ops.depth import reread_depth
from ovmap.ops.lift_numba import attach_visible, label_histogram
from ovmap.ops.postprocess import dbscan_clusters, knn_others, vote_labelled
from ovmap.ops.sam3d import voxelize as voxelize_by_hash
from ovmap.ops.scatter import scatter_count, scatter_max, scatter_min
from ovmap.utils.params import Backend, Range, check, check_fields, choices

MedianOf = Literal["world_z", "depth"]
MEDIAN_OF = choices(MedianOf)
"""What ``filter_frame_masks`` takes the median of: world z (the released code) or camera depth."""

FractionScope = Literal["mask", "frame"]
FRACTION_SCOPES = choices(FractionScope)
"""Whose largest piece sets ``filter_frame_masks``' size cut: each mask's own, or (the released
code's bug) the first mask of the frame that is clustered."""

VoxelOrder = Literal["pixel", "hash"]
VOXEL_ORDERS = choices(VoxelOrder)
"""The order ``voxelize_frame_cloud`` lists a frame's kept points in: pixel order (ours) or the
released ``Voxelize``'s (ascending FNV hash of the voxel)."""

Precision = Literal["float32", "float64"]
PRECISIONS = choices(Precision)
"""How ``unproject_labels`` computes: float32 tensor ops (ours) or float64 numpy arithmetic in
the released code's order (``(u - cx) · d / fx``, then ``np.dot`` with the pose)."""

SMALL_MASK_POINTS = 30
"""Masks of at most this many points are clustered with ``small_eps`` when it is set (the
released code: 0.5 m; reachable only with ``min_points`` < 30, its Replica setting 8)."""


class LiftedMasks(NamedTuple):
    """3D masks of a batch of frames, packed like pytorch3d's ragged clouds.

    Masks of all frames are numbered 0..G-1 in (frame, 2D label) order; mask g's points are
    ``point_idx[mask_idx == g]``. A point appears at most once per mask.

    Attributes:
        point_idx: (E,) int64 index into the scene cloud P.
        mask_idx: (E,) int64 mask of each entry, in 0..G-1.
        mask_frame: (G,) int64 batch position of the frame each mask came from.
        mask_label: (G,) int64 the mask's id in its frame's label image (1..M).
        pixel_count: (G,) int64 pixels of the 2D mask.
        point_count: (G,) int64 points of P the mask lifted onto.
    """

    point_idx: Tensor
    mask_idx: Tensor
    mask_frame: Tensor
    mask_label: Tensor
    pixel_count: Tensor
    point_count: Tensor

    @property
    def num_masks(self) -> int:
        return int(self.mask_frame.shape[0])


def lift_masks_by_projection(
    points: Tensor,
    labels: Tensor,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    depth_tolerance: float = 0.03,
    backend: str = "auto",
) -> LiftedMasks:
    """Attaches 2D masks to the scene points that are visible under them.

    Every point of P is projected into every frame; it joins the mask under its pixel when the
    frame's depth there is valid and agrees with the point's own depth within
    ``depth_tolerance`` (so occluded points and points seen through depth holes are left out).

    Args:
        points: (N, 3) float32 scene cloud P, metres.
        labels: (B, H, W) int mask label images, 0 = none, 1..M = mask.
        depth: (B, H, W) float32 metres, 0 = invalid (raw, synthetic or supplemented).
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``/``labels``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        depth_tolerance: metres a point may differ from the pixel's depth and still attach.
        backend: ``torch`` (tensor ops, any device), ``numba`` (one pass per frame,
            ``ovmap.ops.lift_numba``; float32 CPU inputs) or ``auto`` (numba where it can run).
            numba projects in float64, torch in float32: they attach the same points but for
            those within a rounding of a pixel boundary.

    Returns:
        ``LiftedMasks``; masks that attach no point are left out.

    Example:
        >>> pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])  # the second is occluded
        >>> lab = torch.ones(1, 3, 3, dtype=torch.int32); d = torch.ones(1, 3, 3)
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> lift_masks_by_projection(pts, lab, d, K, torch.eye(4)[None]).point_idx.tolist()
        [0]
    """
    if labels.ndim != 3 or depth.shape != labels.shape:
        raise InputError(
            f"labels and depth must both be (B, H, W); got {tuple(labels.shape)} and {tuple(depth.shape)}"
        )
    check("lift.backend", Backend, backend)
    numba_ok = points.device.type == "cpu" and points.dtype == depth.dtype == torch.float32
    if backend == "numba" and not numba_ok:
        raise InputError("backend='numba' lifts float32 CPU points and depth")
    b, h, w = depth.shape
    if numba_ok and backend != "torch":
        # the same test in one numba pass per frame (ovmap.ops.lift_numba)
        n = points.shape[0]
        pts = points.contiguous().numpy()
        Kb = (K.unsqueeze(0).expand(b, 3, 3) if K.ndim == 2 else K).to(torch.float64).numpy()
        pose = cam_to_world.to(torch.float64).numpy()
        d_np = depth.reshape(b, h * w).contiguous().numpy()
        l_np = labels.reshape(b, h * w).to(torch.int32).contiguous().numpy()
        tol = np.float32(depth_tolerance)
        parts_p, parts_l, parts_f = [], [], []
        for f in range(b):
            pt, lb = np.empty(n, np.int64), np.empty(n, np.int64)
            R, t = np.ascontiguousarray(pose[f, :3, :3]), np.ascontiguousarray(pose[f, :3, 3])
            kf = Kb[f]
            k = attach_visible(
                pts,
                R,
                t,
                kf[0, 0],
                kf[1, 1],
                kf[0, 2],
                kf[1, 2],
                d_np[f],
                l_np[f],
                h,
                w,
                tol,
                pt,
                lb,
            )
            parts_p.append(pt[:k])
            parts_l.append(lb[:k])
            parts_f.append(np.full(k, f, np.int64))
        frame, point, lab = (
            torch.from_numpy(np.concatenate(x)) for x in (parts_f, parts_p, parts_l)
        )
        return _pack(frame, point, lab, labels)
    visible, pix = depth_visible(points, K, cam_to_world, depth, depth_tolerance)
    lab = torch.gather(labels.reshape(b, h * w).long(), 1, pix)  # (B, N)
    frame, point = (visible & (lab > 0)).nonzero(as_tuple=True)
    return _pack(frame, point, lab[frame, point], labels)


def depth_visible(
    points: Tensor, K: Tensor, cam_to_world: Tensor, depth: Tensor, depth_tolerance: float
) -> tuple[Tensor, Tensor]:
    """Which points each frame sees: the lift's test (``lift_masks_by_projection``), also the
    score stage's (``ovmap.stages.score.SeenFrames``).

    A point is seen when it lies in front of the camera, its nearest pixel centre is inside the
    image, the depth there is valid (> 0) and within ``depth_tolerance`` of the point's own.

    Args:
        points: (N, 3) world points, metres (their dtype is the projection's).
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        depth: (B, H, W) metres, 0 = invalid.
        depth_tolerance: metres.

    Returns:
        ``(visible (B, N) bool, pixel (B, N) int64)``: the test, and each point's flat pixel
        ``v · W + u`` (clamped into the image where it falls outside).

    Example:
        >>> pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])  # the second is occluded
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> depth_visible(pts, K, torch.eye(4)[None], torch.ones(1, 3, 3), 0.03)[0].tolist()
        [[True, False]]
    """
    b, h, w = depth.shape
    proj = project_to_cameras(points, K.to(points.dtype), cam_to_world.to(points.dtype))
    # Clamped before the cast, so a point near the camera plane cannot overflow int64.
    uv = torch.round(proj.uv.clamp(-1.0, 1e7)).long()  # (B, N, 2) nearest pixel centre
    u, v = uv[..., 0], uv[..., 1]
    inside = (proj.z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # (B, N)
    pix = v.clamp(0, h - 1) * w + u.clamp(0, w - 1)
    d = torch.gather(depth.reshape(b, h * w).to(points.dtype), 1, pix)
    return inside & (d > 0) & ((d - proj.z).abs() <= depth_tolerance), pix


def _pack(frame: Tensor, point: Tensor, lab: Tensor, labels: Tensor) -> LiftedMasks:
    """``LiftedMasks`` of (E,) attached (frame, point, label) triples, each pair at most once;
    ``labels`` (B, H, W) gives the 2D masks' pixel counts."""
    b = labels.shape[0]
    num_labels = int(labels.max()) + 1 if labels.numel() else 1
    key = frame * num_labels + lab
    mask_keys, mask_idx = _compact(key, b * num_labels)  # (G,), (E,)
    mask_frame, mask_label = mask_keys // num_labels, mask_keys % num_labels
    if labels.device.type == "cpu":  # torch.bincount over B·H·W labels is ~40× slower
        flat = labels.reshape(b, -1).to(torch.int32).contiguous().numpy()
        pixel_hist = torch.from_numpy(label_histogram(flat, num_labels)).view(-1)
    else:
        offsets = torch.arange(b, device=labels.device).view(b, 1) * num_labels
        pixel_hist = torch.bincount(
            (labels.reshape(b, -1).long() + offsets).reshape(-1), minlength=b * num_labels
        )
    pixel_count = pixel_hist.view(b, num_labels)[mask_frame, mask_label]
    point_count = torch.bincount(mask_idx, minlength=mask_keys.shape[0])
    return LiftedMasks(point, mask_idx, mask_frame, mask_label, pixel_count, point_count)


def mask_scores(
    pixel_count: Tensor, point_count: Tensor, alpha: float = 1.0, beta: float = 1.0
) -> Tensor:
    """The paper's 3D mask score (eq. 5): α · pixel count + β · point count, (G,) float32.

    The only place eq. 5 is computed: the lift stage scores its masks here
    (``ovmap.stages.lift.LiftResult``), each mask's score, frame and label become its
    ``ovmap.ops.groups.BestView`` record, and the merge keeps the higher-scored one.

    Args:
        pixel_count: (G,) int64 pixels of each 2D mask.
        point_count: (G,) int64 points of P each mask lifted onto.
        alpha: weight of the pixels (``lift.alpha``).
        beta: weight of the points (``lift.beta``).

    Example:
        >>> mask_scores(torch.tensor([10]), torch.tensor([4]), alpha=0.5, beta=2.0).tolist()
        [13.0]
    """
    return alpha * pixel_count.to(torch.float32) + beta * point_count.to(torch.float32)


def keep_masks(lifted: LiftedMasks, keep: Tensor) -> LiftedMasks:
    """Keeps the masks where ``keep`` (G,) bool is True and renumbers them 0..G'-1.

    Example:
        >>> m = LiftedMasks(*[torch.tensor(x) for x in ([5, 6, 7], [0, 1, 1], [0, 0], [1, 2], [9, 9], [1, 2])])
        >>> keep_masks(m, torch.tensor([False, True])).point_idx.tolist()
        [6, 7]
    """
    new_id = torch.cumsum(keep.long(), 0) - 1
    entry = keep[lifted.mask_idx]
    return LiftedMasks(
        lifted.point_idx[entry],
        new_id[lifted.mask_idx[entry]],
        lifted.mask_frame[keep],
        lifted.mask_label[keep],
        lifted.pixel_count[keep],
        lifted.point_count[keep],
    )


# ------------------------------------------------------------------------- unprojection lift


class FrameCloud(NamedTuple):
    """The valid-depth pixels of B frames as world points, packed frame after frame.

    Points come in (frame, pixel raster) order; frame b's points are those with ``frame == b``.

    Attributes:
        xyz: (P, 3) float world points, metres.
        frame: (P,) int64 batch position of each point, non-decreasing.
        pixel: (P,) int64 flat pixel index ``v * W + u`` it was unprojected from.
        depth: (P,) float its camera depth, metres (> 0).
        label: (P,) int64 the 2D mask id of its pixel, 0 = none.
    """

    xyz: Tensor
    frame: Tensor
    pixel: Tensor
    depth: Tensor
    label: Tensor

    @property
    def num_points(self) -> int:
        return int(self.frame.shape[0])

    def select(self, keep: Tensor) -> FrameCloud:
        """The points where ``keep`` ((P,) bool, or ascending (P',) int64 indices) selects."""
        return FrameCloud(*(t[keep] for t in self))


@dataclasses.dataclass(frozen=True)
class MaskFilter:
    """Settings of ``filter_frame_masks``; the defaults are the released code's (ScanNet). The
    config's ``lift.mask_filter`` node is this record (``lift.dbscan=true`` switches it on).

    Attributes:
        eps: DBSCAN radius, metres.
        min_samples: DBSCAN core size (self included).
        min_points: a mask needs more than this many points to be kept (Replica: 8).
        max_median: a mask's median of ``median_of`` must be below this (metres); None = no cut.
        median_of: ``world_z`` (the released code; height on ScanNet) or ``depth`` (camera z).
        min_fraction: pieces under this fraction of the largest piece are dropped.
        fraction_scope: ``mask`` (each mask's own largest piece) or ``frame`` (the released bug).
        noise_as_label: the released handling of DBSCAN noise: it counts as a piece when the
            largest one is found (it sets the size cut, and is kept when it is the largest).
        small_eps: DBSCAN radius of masks of at most ``SMALL_MASK_POINTS`` points (release 0.5).
    """

    eps: Annotated[float, Range(gt=0, what="metres")] = 0.1
    min_samples: Annotated[int, Range(ge=1)] = 5
    min_points: Annotated[int, Range(ge=0)] = 50
    max_median: Annotated[float, Range(what="metres")] | None = 2.5
    median_of: MedianOf = "world_z"
    min_fraction: Annotated[float, Range(ge=0, le=1)] = 0.6
    fraction_scope: FractionScope = "mask"
    noise_as_label: bool = True
    small_eps: Annotated[float, Range(gt=0, what="metres")] | None = None

    def __post_init__(self):
        check_fields(self, "lift.mask_filter")
        if not isinstance(self.noise_as_label, bool):
            raise InputError(
                f"lift.mask_filter.noise_as_label must be true or false; got {self.noise_as_label!r}"
            )

    def asdict(self) -> dict:
        """The settings as ``filter_frame_masks``'s keyword arguments."""
        return dataclasses.asdict(self)


class NearestFramePoint(NamedTuple):
    """Scene points attached to their nearest frame-cloud point of each frame.

    Attributes:
        frame: (E,) int64 batch position.
        point: (E,) int64 index into the scene cloud P; entries in (frame, point) order.
        source: (E,) int64 index into the frame cloud of the nearest point of that frame.
    """

    frame: Tensor
    point: Tensor
    source: Tensor


def unproject_labels(
    labels: Tensor,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    precision: str = "float32",
    depth_scale: float | None = None,
) -> FrameCloud:
    """Unprojects every pixel with valid depth, carrying the mask id under it (paper III-A).

    A pixel (u, v) with depth d becomes ``T · K⁻¹ · (u·d, v·d, d)``, pixel centres at integers.
    ``precision="float64"`` computes it as the released code's ``camera2world`` does: in float64,
    ``x = (u − cx) · d / fx``, ``y = (v − cy) · d / fy``, then ``np.dot((x, y, d, 1), Tᵀ)``
    frame by frame (its arithmetic, so its voxel cells and 3 cm tests come out the same); with
    ``depth_scale`` (the images' units per metre, ScanNet's 1000) the depth is first re-read
    as ``round(d · scale) / scale`` in float64, the value the release gets from dividing its
    uint16 PNG by 1000.0 (exact for depth stored in whole units: float32 holds them to well
    under half a unit).

    Args:
        labels: (B, H, W) int mask label images, 0 = none, 1..M = mask.
        depth: (B, H, W) float metres, 0 = invalid (raw, synthetic or supplemented).
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``/``labels``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        precision: ``float32`` (tensor ops in ``depth``'s dtype) or ``float64`` (the release's).
        depth_scale: with ``float64``: units per metre the depth was stored in; None = as given.

    Returns:
        ``FrameCloud`` of the B frames' valid pixels, on ``depth``'s device; in ``depth``'s
        dtype, or float64 with ``precision="float64"``.

    Example:
        >>> K = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]])
        >>> c = unproject_labels(torch.tensor([[[0, 2]]]), torch.tensor([[[1.0, 2.0]]]), K, torch.eye(4)[None])
        >>> c.xyz.tolist(), c.label.tolist()
        ([[0.0, 0.0, 1.0], [2.0, 0.0, 2.0]], [0, 2])
    """
    _check_images(labels, depth)
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
    if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"depth_scale must be a positive number or None; got {depth_scale!r}")
    if precision == "float64":
        return _unproject_labels_float64(labels, depth, K, cam_to_world, depth_scale)
    world = unproject_depth(depth, K, cam_to_world)  # (B, H, W, 3)
    frame, v, u = (depth > 0).nonzero(as_tuple=True)  # (P,) raster order per frame
    w = depth.shape[2]
    return FrameCloud(
        world[frame, v, u], frame, v * w + u, depth[frame, v, u], labels[frame, v, u].long()
    )


def unproject_like_release(
    depth: Tensor, K: Tensor, cam_to_world: Tensor, depth_scale: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Valid-depth pixels unprojected in the released OV-MAP code's float64 arithmetic.

    The release's ``camera2world``: ``x = (u − cx) · d / fx``, ``y = (v − cy) · d / fy``, then
    ``np.dot((x, y, d, 1), Tᵀ)`` frame by frame, pixels in raster order; with ``depth_scale``
    the depth is first re-read as ``round(d · scale) / scale`` (its uint16 PNG / 1000.0).

    Args:
        depth: (B, H, W) float metres, 0 = invalid.
        K: (B, 3, 3) or (3, 3) intrinsics.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        depth_scale: the images' units per metre (ScanNet 1000); None = the depth as given.

    Returns:
        (xyz (P, 3) float64, frame (P,), v (P,), u (P,), z (P,) float64 camera depth after the
        re-reading) numpy arrays on the CPU.

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
        >>> xyz, frame, v, u, z = unproject_like_release(torch.ones(1, 2, 2), K, torch.eye(4)[None])
        >>> xyz[:, 0].tolist(), u.tolist()
        ([-0.5, 0.0, -0.5, 0.0], [0, 1, 0, 1])
    """
    b = depth.shape[0]
    d = reread_depth(depth.detach().cpu(), depth_scale).numpy()  # (B, H, W) float64
    k = K.detach().cpu().numpy().astype(np.float64)
    k = np.broadcast_to(k, (b, 3, 3)) if k.ndim == 2 else k
    pose = cam_to_world.detach().cpu().numpy().astype(np.float64)  # (B, 4, 4)
    frame, v, u = np.nonzero(d > 0)  # (P,) raster order per frame
    z = d[frame, v, u]
    xyz = np.empty((z.shape[0], 3), dtype=np.float64)
    bounds = np.searchsorted(frame, np.arange(b + 1))
    for i in range(b):
        lo, hi = bounds[i], bounds[i + 1]
        if lo == hi:
            continue
        fx, fy, cx, cy = k[i, 0, 0], k[i, 1, 1], k[i, 0, 2], k[i, 1, 2]
        cam = np.ones((hi - lo, 4), dtype=np.float64)
        cam[:, 0] = (u[lo:hi].astype(np.float64) - cx) * z[lo:hi] / fx
        cam[:, 1] = (v[lo:hi].astype(np.float64) - cy) * z[lo:hi] / fy
        cam[:, 2] = z[lo:hi]
        xyz[lo:hi] = np.dot(cam, np.transpose(pose[i]))[:, :3]
    return xyz, frame, v, u, z


def _unproject_labels_float64(
    labels: Tensor, depth: Tensor, K: Tensor, cam_to_world: Tensor, depth_scale: float | None
) -> FrameCloud:
    """``unproject_labels`` in float64 numpy, in the released ``camera2world``'s order."""
    w = depth.shape[2]
    xyz, frame, v, u, z = unproject_like_release(depth, K, cam_to_world, depth_scale)
    device = depth.device
    frame_t = torch.from_numpy(frame.astype(np.int64)).to(device)
    v_t = torch.from_numpy(v.astype(np.int64)).to(device)
    u_t = torch.from_numpy(u.astype(np.int64)).to(device)
    return FrameCloud(
        torch.from_numpy(xyz).to(device),
        frame_t,
        v_t * w + u_t,
        torch.from_numpy(z).to(device),  # the camera depth the release divides by
        labels[frame_t, v_t, u_t].long(),
    )


def voxelize_frame_cloud(cloud: FrameCloud, voxel_size: float, order: str = "pixel") -> FrameCloud:
    """Keeps one point per (frame, voxel): the one of the lowest pixel index.

    Voxels are ``floor(xyz / voxel_size)`` cells of the world grid (the released code's
    ``Voxelize``, whose pick inside a voxel follows an unstable sort; ours is the first pixel).
    ``order="hash"`` lists each frame's kept points as the release's ``Voxelize`` returns them:
    in ascending FNV-1a hash of their voxel (``ovmap.ops.sam3d.voxelize``, the same class), which
    decides which piece scikit-learn's DBSCAN gives a border point to in the per-mask filter.

    Args:
        cloud: ``FrameCloud`` (P points).
        voxel_size: voxel edge, metres (released: 0.03).
        order: ``pixel`` (the kept points in their original order) or ``hash`` (the release's).

    Returns:
        ``FrameCloud`` of the kept points, frame by frame, in ``order``.

    Example:
        >>> t = torch.tensor
        >>> c = FrameCloud(t([[0.01, 0, 0], [0.02, 0, 0], [0.05, 0, 0]]), t([0, 0, 0]), t([0, 1, 2]), t([1.0, 1, 1]), t([1, 2, 2]))
        >>> voxelize_frame_cloud(c, 0.03).label.tolist()
        [1, 2]
    """
    if not (isinstance(voxel_size, int | float) and voxel_size > 0 and math.isfinite(voxel_size)):
        raise InputError(f"voxel_size must be a positive number of metres; got {voxel_size!r}")
    if order not in VOXEL_ORDERS:
        raise InputError(f"voxel order must be one of {', '.join(VOXEL_ORDERS)}; got {order!r}")
    n = cloud.num_points
    if n == 0:
        return cloud
    if order == "hash":  # per frame: its own minimum cell, its voxels by FNV hash
        return cloud.select(voxelize_by_hash(cloud.xyz, voxel_size, segment=cloud.frame))
    cell = torch.floor(cloud.xyz.to(torch.float64) / voxel_size).long()  # (P, 3)
    cell = torch.cat([cloud.frame[:, None], cell - cell.min(dim=0).values], dim=1)  # (P, 4)
    extent = (cell.max(dim=0).values + 1).tolist()
    if math.prod(extent) < 2**62:  # one int64 key per (frame, voxel): a flat unique is fast
        key = ((cell[:, 0] * extent[1] + cell[:, 1]) * extent[2] + cell[:, 2]) * extent[3]
        _, voxel = torch.unique(key + cell[:, 3], return_inverse=True)  # (P,)
    else:
        _, voxel = torch.unique(cell, dim=0, return_inverse=True)
    pos = torch.arange(n, device=cloud.frame.device)
    first, _ = scatter_min(pos, voxel, int(voxel.max()) + 1, fill=n)  # (V,) lowest index
    return cloud.select(torch.sort(first).values)


def smooth_frame_labels(cloud: FrameCloud, k: int = 20) -> Tensor:
    """kNN majority smoothing of the labels inside each frame (the released code's semantics).

    Each point looks at its k nearest other points of its frame (all of them when the frame has
    fewer); unlabelled neighbours (0) are ignored; it takes the most frequent label among the
    rest, ties to the lowest id, and keeps its own label when no neighbour is labelled. So an
    unlabelled point amid labelled ones gets a label. Unlike ``ovmap.ops.postprocess.knn_smooth``,
    the point itself does not vote and unlabelled neighbours do not count. Equidistant
    neighbours at the k-th place are chosen by the KD-tree, as in the released code.

    Args:
        cloud: ``FrameCloud`` (P points).
        k: neighbours (released: 20).

    Returns:
        (P,) int64 smoothed labels, on the cloud's device.

    Example:
        >>> t = torch.tensor
        >>> xyz = t([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
        >>> c = FrameCloud(xyz, t([0, 0, 0, 0]), t([0, 1, 2, 3]), t([1.0] * 4), t([1, 2, 0, 1]))
        >>> smooth_frame_labels(c, k=2).tolist()
        [2, 1, 1, 2]
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"smoothing k must be an int >= 1; got {k!r}")
    n = cloud.num_points
    if n <= 1:
        return cloud.label.clone()
    xyz = cloud.xyz.detach().cpu().to(torch.float64).numpy()
    frame = cloud.frame.cpu()
    label = cloud.label.cpu()
    spacing = 2.0 * float(np.ptp(xyz, axis=0).max()) + 1.0  # frames farther apart than any pair
    coords = np.concatenate([xyz, frame.numpy()[:, None] * spacing], axis=1)  # (P, 4)
    # unbalanced trees build ~2x faster
    nbr = knn_others(coords, k, balanced_tree=False, compact_nodes=False)  # (P, k')
    votes = label[nbr]  # (P, k')
    ok = (votes > 0) & (frame[nbr] == frame[:, None])  # labelled neighbours of the same frame
    out = vote_labelled(votes, ok, label)
    return out.to(cloud.label.device)


def filter_frame_masks(
    cloud: FrameCloud,
    eps: float = 0.1,
    min_samples: int = 5,
    min_points: int = 50,
    max_median: float | None = 2.5,
    median_of: str = "world_z",
    min_fraction: float = 0.6,
    fraction_scope: str = "mask",
    noise_as_label: bool = True,
    small_eps: float | None = None,
) -> Tensor:
    """The released per-frame mask cleanup: size and height tests, then DBSCAN pieces.

    Every mask of every frame (points with one (frame, label)) at once:

    1. it is kept only when it has more than ``min_points`` points and the median of its
       points' ``median_of`` (world z, or camera depth) is below ``max_median``;
    2. DBSCAN (``dbscan_clusters``: scikit-learn's labelling, ``eps``, ``min_samples``) splits it
       into pieces and noise;
    3. pieces of at least ``min_fraction`` × the largest piece are kept, and so is the largest
       piece itself (ties: scikit-learn's lowest label). With ``noise_as_label`` (the released
       code) the noise counts as a piece here: it can set the size cut, and when it is at least
       as large as every piece (the released ``argmax`` over labels starting at -1) the noise
       points are kept too. ``fraction_scope="frame"`` reproduces the released code's bug of
       taking the size cut of the frame's first clustered mask (lowest id) for all its masks.

    Points of rejected masks, dropped pieces and dropped noise lose their label (0); kept
    points keep their mask's label (pieces of one mask stay one mask).

    Args:
        cloud: ``FrameCloud`` (P points) after any voxelization and smoothing.
        eps, min_samples, min_points, max_median, median_of, min_fraction, fraction_scope,
            noise_as_label, small_eps: see ``MaskFilter``.

    Returns:
        (P,) int64 labels, 0 where the cleanup removed the label.

    Example:
        >>> t = torch.tensor
        >>> xyz = torch.cat([torch.rand(60, 3) * 0.1, torch.rand(6, 3) * 0.1 + 1.0])
        >>> c = FrameCloud(xyz, torch.zeros(66, dtype=torch.long), torch.arange(66), torch.ones(66), torch.ones(66, dtype=torch.long))
        >>> filter_frame_masks(c).tolist() == [1] * 60 + [0] * 6  # the small far piece goes
        True
    """
    _check_filter_args(eps, min_samples, min_points, max_median, median_of, min_fraction)
    if fraction_scope not in FRACTION_SCOPES:
        raise InputError(
            f"fraction_scope must be one of {', '.join(FRACTION_SCOPES)}; got {fraction_scope!r}"
        )
    if small_eps is not None and not small_eps > 0:
        raise InputError(f"small_eps must be > 0 metres or None; got {small_eps}")
    label = cloud.label
    device = label.device
    labelled = (label > 0).nonzero().squeeze(1)  # (E,)
    if labelled.numel() == 0:
        return label.clone()
    num_labels = int(label.max()) + 1
    num_frames = int(cloud.frame.max()) + 1
    mask_key, mask_of = _compact(
        cloud.frame[labelled] * num_labels + label[labelled], num_frames * num_labels
    )  # (G,), (E,) masks in (frame, label) order
    g = int(mask_key.shape[0])
    size = scatter_count(mask_of, g)  # (G,)
    keep_mask = size > min_points
    if max_median is not None:
        value = cloud.xyz[labelled, 2] if median_of == "world_z" else cloud.depth[labelled]
        keep_mask &= _group_median(value.to(torch.float64), mask_of, g) < max_median

    # DBSCAN inside the masks that passed; the instance of a point is its mask.
    inst = torch.full_like(label, -1)
    sel = keep_mask[mask_of]
    inst[labelled[sel]] = mask_of[sel]
    if small_eps is None:
        piece = dbscan_clusters(cloud.xyz, inst, eps, min_samples)  # (P,)
    else:
        small = (inst >= 0) & (size <= SMALL_MASK_POINTS)[inst.clamp_min(0)]
        piece = dbscan_clusters(cloud.xyz, torch.where(small, -1, inst), eps, min_samples)
        extra = dbscan_clusters(cloud.xyz, torch.where(small, inst, -1), small_eps, min_samples)
        offset = int(piece.max()) + 1
        piece = torch.where(extra >= 0, extra + offset, piece)
    in_piece = piece >= 0
    num_pieces = int(piece.max()) + 1
    piece_mask = torch.full((num_pieces,), -1, dtype=torch.int64, device=device)
    piece_mask[piece[in_piece]] = inst[in_piece]  # (C,) every piece lies in one mask
    piece_size = scatter_count(piece[in_piece], num_pieces)  # (C,)
    noise_point = (inst >= 0) & ~in_piece
    noise = scatter_count(inst[noise_point], g)  # (G,)

    # Largest piece of each mask, ties to the lowest id (= scikit-learn's lowest label).
    ids = torch.arange(num_pieces, device=device)
    rank = piece_size * (num_pieces + 1) + (num_pieces - ids)  # size first, then lower id
    best, _ = scatter_max(rank, piece_mask.clamp_min(0), g, fill=0)  # (G,)
    largest = best // (num_pieces + 1)  # 0 where a mask has no piece
    best_piece = torch.where(largest > 0, num_pieces - best % (num_pieces + 1), -1)
    if noise_as_label:
        top = torch.maximum(largest, noise)
        noise_wins = (noise > 0) & (noise >= largest)
    else:
        top, noise_wins = largest, torch.zeros_like(keep_mask)
    cut = min_fraction * top.to(torch.float64)  # (G,)
    if fraction_scope == "frame":  # the size cut of each frame's first clustered mask
        frame_of = mask_key // num_labels
        cand = keep_mask.nonzero().squeeze(1)
        first, _ = scatter_min(cand, frame_of[cand], num_frames, fill=g)
        cut = torch.where(keep_mask, cut[first[frame_of].clamp_max(g - 1)], cut)
    keep_piece = piece_size.to(torch.float64) >= cut[piece_mask]
    keep_piece |= (ids == best_piece[piece_mask]) & ~noise_wins[piece_mask]
    kept = torch.zeros_like(in_piece)
    kept[in_piece] = keep_piece[piece[in_piece]]
    kept[noise_point] = noise_wins[inst[noise_point]]
    return torch.where(kept, label, 0)


def attach_to_scene(
    points: Tensor,
    cloud: FrameCloud,
    K: Tensor,
    cam_to_world: Tensor,
    image_size: tuple[int, int],
    radius: float = 0.03,
) -> NearestFramePoint:
    """For every frame, attaches each scene point to its nearest frame-cloud point within ``radius``.

    Scene points are first culled to each frame's frustum widened by ``radius``
    (``points_near_frustum``, one GEMM on the inputs' device), which keeps every point that has
    a frame point within ``radius``; the nearest-neighbour search (scipy's cKDTree, float64) runs
    on the CPU for all frames at once (the frame index is a 4th coordinate, spaced farther apart
    than ``radius``) and its result comes back on the inputs' device. A point at exactly
    ``radius`` attaches (the released code drops only distances > 0.03); equidistant nearest
    points are chosen by the KD-tree.

    Args:
        points: (N, 3) float scene cloud P, metres.
        cloud: ``FrameCloud`` of B frames.
        K: (B, 3, 3) or (3, 3) intrinsics the cloud was unprojected with.
        cam_to_world: (B, 4, 4) its poses.
        image_size: (H, W) of the unprojected images.
        radius: metres (released: 0.03).

    Returns:
        ``NearestFramePoint``.

    Example:
        >>> t = torch.tensor
        >>> c = FrameCloud(t([[0.0, 0, 1]]), t([0]), t([4]), t([1.0]), t([1]))
        >>> K = t([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> attach_to_scene(t([[0.0, 0, 1.02], [0.0, 0, 1.1]]), c, K, torch.eye(4)[None], (3, 3)).point.tolist()
        [0]
    """
    if not radius > 0:
        raise InputError(f"radius must be > 0 metres; got {radius}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    device = points.device
    b = cam_to_world.shape[0]
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    n = cloud.num_points
    if n == 0 or points.shape[0] == 0:
        return NearestFramePoint(empty, empty, empty)
    depth = cloud.depth.to(points.dtype)
    near, _ = scatter_min(depth, cloud.frame, b, fill=math.inf)
    far, _ = scatter_max(depth, cloud.frame, b, fill=-math.inf)
    has = torch.isfinite(near)  # (B,) frames with points
    rng = torch.stack([torch.where(has, near, 0.0), torch.where(has, far, 0.0)], dim=1)
    inside = points_near_frustum(points, K, cam_to_world, image_size, rng, radius + 1e-6)
    qf, qp = (inside & has[:, None]).nonzero(as_tuple=True)  # (Q,) candidate (frame, point)
    if qf.numel() == 0:
        return NearestFramePoint(empty, empty, empty)
    spacing = 2.0 * radius + 1.0
    data = torch.cat(
        [cloud.xyz.to(torch.float64), cloud.frame[:, None].to(torch.float64) * spacing], dim=1
    )
    query = torch.cat(
        [points[qp].to(torch.float64), qf[:, None].to(torch.float64) * spacing], dim=1
    )
    tree = cKDTree(data.detach().cpu().numpy(), balanced_tree=False, compact_nodes=False)
    dist, idx = tree.query(
        query.detach().cpu().numpy(), k=1, distance_upper_bound=radius * (1 + 1e-9)
    )
    found = torch.from_numpy((idx < n) & (dist <= radius)).to(device)
    source = torch.from_numpy(np.minimum(idx, n - 1).astype(np.int64)).to(device)
    return NearestFramePoint(qf[found], qp[found], source[found])


def lift_masks_by_unprojection(
    points: Tensor,
    labels: Tensor,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    radius: float = 0.03,
    *,
    voxel_size: float | None = None,
    smooth_k: int = 0,
    mask_filter: MaskFilter | None = None,
    drop_unlabelled: bool = False,
    precision: str = "float32",
    depth_scale: float | None = None,
    voxel_order: str = "pixel",
) -> LiftedMasks:
    """Lifts 2D masks by unprojecting the pixels and attaching P's points to them (paper III-A).

    Each frame's valid-depth pixels become world points carrying their mask id
    (``unproject_labels``); optionally the released code's per-frame cleanup runs on them, each
    step on its own: ``voxel_size`` (``voxelize_frame_cloud``), ``smooth_k``
    (``smooth_frame_labels``), ``mask_filter`` (``filter_frame_masks``). Then every scene point
    joins the mask of its nearest pixel point of each frame within ``radius``
    (``attach_to_scene``). A nearest point without a mask attaches the scene point to no mask:
    unlabelled pixels stay in the cloud (the paper's plain lift) unless ``drop_unlabelled``
    removes them first (the released code, whose cleanup keeps only labelled points), so that
    scene points near them may attach to a labelled pixel a little farther away.

    Args:
        points: (N, 3) float32 scene cloud P, metres.
        labels: (B, H, W) int mask label images, 0 = none, 1..M = mask.
        depth: (B, H, W) float32 metres, 0 = invalid (raw, synthetic or supplemented).
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``/``labels``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        radius: metres between a scene point and its nearest pixel point (released: 0.03).
        voxel_size: voxelize each frame's cloud (released: 0.03); None = off.
        smooth_k: kNN label smoothing inside each frame (released: 20); 0 = off.
        mask_filter: the released size/height/DBSCAN cleanup (``MaskFilter()``); None = off.
        drop_unlabelled: remove unlabelled pixel points before attaching.
        precision: ``float32`` or ``float64`` (``unproject_labels``: the released code's
            float64 unprojection; the voxel cells, kNN smoothing, median and DBSCAN then see
            float64 points, and the attach takes them rounded to float32, as the release
            uploads them to its GPU nearest-neighbour search).
        depth_scale: with ``float64``: the depth images' units per metre (``unproject_labels``).
        voxel_order: ``pixel`` or ``hash`` (``voxelize_frame_cloud``).

    Returns:
        ``LiftedMasks`` as ``lift_masks_by_projection`` gives them: pixel counts of the 2D masks,
        point counts of P's points attached; masks that attach no point are left out.

    Example:
        >>> pts = torch.tensor([[0.0, 0.0, 1.01], [0.0, 0.0, 2.0]])  # the second is behind
        >>> lab = torch.ones(1, 3, 3, dtype=torch.int32); d = torch.ones(1, 3, 3)
        >>> K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
        >>> lift_masks_by_unprojection(pts, lab, d, K, torch.eye(4)[None]).point_idx.tolist()
        [0]
    """
    _check_images(labels, depth)
    if not radius > 0:
        raise InputError(f"radius must be > 0 metres; got {radius}")
    if isinstance(smooth_k, bool) or not isinstance(smooth_k, int) or smooth_k < 0:
        raise InputError(f"smooth_k must be an int >= 0 (0 = off); got {smooth_k!r}")
    cloud = unproject_labels(labels, depth, K, cam_to_world, precision, depth_scale)
    if voxel_size is not None:
        cloud = voxelize_frame_cloud(cloud, voxel_size, voxel_order)
    if smooth_k:
        cloud = cloud._replace(label=smooth_frame_labels(cloud, smooth_k))
    if mask_filter is not None:
        cloud = cloud._replace(label=filter_frame_masks(cloud, **mask_filter.asdict()))
    if drop_unlabelled:
        cloud = cloud.select(cloud.label > 0)
    if precision == "float64":  # the release's GPU kNN takes float32 coordinates
        cloud = cloud._replace(xyz=cloud.xyz.to(torch.float32), depth=cloud.depth.to(torch.float32))
    near = attach_to_scene(points, cloud, K, cam_to_world, tuple(labels.shape[1:]), radius)
    lab = cloud.label[near.source]
    keep = lab > 0
    return _pack(near.frame[keep], near.point[keep], lab[keep], labels)


def _compact(key: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """``torch.unique(key, return_inverse=True)`` for int64 keys in ``[0, size)``, by counting
    (much faster than sorting on the CPU when ``size`` is not far above ``len(key)``)."""
    present = torch.bincount(key, minlength=size) > 0  # (size,)
    rank = torch.cumsum(present, 0) - 1
    return present.nonzero().squeeze(1), rank[key]


def _check_images(labels: Tensor, depth: Tensor) -> None:
    if labels.ndim != 3 or depth.shape != labels.shape:
        raise InputError(
            f"labels and depth must both be (B, H, W); got {tuple(labels.shape)} and {tuple(depth.shape)}"
        )
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise InputError(f"labels must be an integer image; got {labels.dtype}")
    if labels.numel() and int(labels.min()) < 0:
        raise InputError(f"labels must be >= 0 (0 = no mask); got {int(labels.min())}")


def _check_filter_args(eps, min_samples, min_points, max_median, median_of, min_fraction) -> None:
    if not eps > 0:
        raise InputError(f"DBSCAN eps must be > 0 metres; got {eps}")
    if isinstance(min_samples, bool) or not isinstance(min_samples, int) or min_samples < 1:
        raise InputError(f"DBSCAN min_samples must be an int >= 1; got {min_samples!r}")
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 0:
        raise InputError(f"min_points must be an int >= 0; got {min_points!r}")
    if max_median is not None and not math.isfinite(max_median):
        raise InputError(f"max_median must be a number of metres or None; got {max_median}")
    if median_of not in MEDIAN_OF:
        raise InputError(f"median_of must be one of {', '.join(MEDIAN_OF)}; got {median_of!r}")
    if not 0 <= min_fraction <= 1:
        raise InputError(f"min_fraction must be in [0, 1]; got {min_fraction}")


def _group_median(value: Tensor, group: Tensor, num_groups: int) -> Tensor:
    """(G,) median of ``value`` (E,) per group (numpy's: the mean of the two middle values)."""
    order = torch.argsort(value, stable=True)
    order = order[torch.argsort(group[order], stable=True)]  # by group, then value
    ordered = value[order]
    count = scatter_count(group, num_groups)
    start = torch.cumsum(count, 0) - count
    lo = (start + (count - 1).clamp_min(0) // 2).clamp_max(max(value.shape[0] - 1, 0))
    hi = (start + count // 2).clamp_max(max(value.shape[0] - 1, 0))
    return torch.where(count > 0, (ordered[lo] + ordered[hi]) / 2, math.nan)
