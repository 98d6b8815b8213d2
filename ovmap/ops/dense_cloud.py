"""The released OV-MAP code's synthetic depth: a dense cloud fused from filtered raw depth, one pixel per point.

The authors' code (``utils/depth_pc_util.py``: ``build_scene_point_cloud``,
``render_point_cloud_to_depth_image``) does not splat the scan: it unprojects the raw depth of
some frames, cuts each frame's points at a world height, cleans them with open3d's statistical
and radius outlier removals, concatenates them, keeps the points within 8 cm of the scan, and
renders that cloud with a z-buffer of one pixel per point. The functions here do the same with
scipy's ``cKDTree`` in float64 (no open3d at run time): ``statistical_inliers`` and
``radius_inliers`` reproduce open3d's ``remove_statistical_outlier`` and
``remove_radius_outlier`` (``tests/ops/test_dense_cloud.py`` compares them with open3d's own),
``fuse_dense_cloud`` the per-frame fusion and ``render_points_one_pixel`` the render.
``round_depth_mm`` is what the release's uint16-millimetre PNG cache does to a render that is
read back.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.lift import unproject_like_release


def _xyz(points: Tensor, name: str = "points") -> np.ndarray:
    if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise InputError(f"{name} must be an (N, 3) tensor; got {shape}")
    xyz = points.detach().cpu().to(torch.float64).numpy()
    if not np.isfinite(xyz).all():
        raise InputError(f"{name} must be finite; got inf or NaN coordinates")
    return xyz


def _check_count(name: str, value: int) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise InputError(f"{name} must be an int >= 1; got {value!r}")
    return int(value)


def _check_positive(name: str, value: float) -> float:
    if not float(value) > 0:
        raise InputError(f"{name} must be > 0; got {value!r}")
    return float(value)


def statistical_inliers(points: Tensor, nb_neighbors: int = 20, std_ratio: float = 2.0) -> Tensor:
    """Which points open3d's ``remove_statistical_outlier(nb_neighbors, std_ratio)`` keeps.

    What open3d 0.20 computes (``PointCloud::RemoveStatisticalOutliers``): each point's mean
    distance ``d_i`` to its ``k = min(nb_neighbors, N)`` nearest points, the point itself
    (distance 0) counted among them; the mean of the positive ``d_i`` divided by N (all
    points, a ``d_i`` of 0 adds nothing but still counts); a standard deviation over the
    positive ``d_i`` about that mean with Bessel's correction (divided by ``N - 1``). A point
    is kept when ``0 < d_i < mean + std_ratio · std`` (strict): points whose neighbours all
    coincide with them are dropped, and a single point (std 0/0) is dropped too.

    Args:
        points: (N, 3) float points, metres (any device; the search runs on the CPU in float64).
        nb_neighbors: k, the point itself included.
        std_ratio: how many standard deviations above the mean a mean distance may reach.

    Returns:
        (N,) bool, True = kept, on ``points``' device.

    Raises:
        InputError: points not (N, 3) or not finite, nb_neighbors < 1, std_ratio <= 0.

    Example:
        >>> g = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij"), -1)
        >>> pts = torch.cat([torch.cat([g.reshape(-1, 2), torch.zeros(36, 1)], 1), torch.tensor([[2.5, 2.5, 9.0]])])
        >>> keep = statistical_inliers(pts, nb_neighbors=4)
        >>> int(keep.sum()), bool(keep[-1])
        (36, False)
    """
    xyz = _xyz(points)
    k = _check_count("nb_neighbors", nb_neighbors)
    ratio = _check_positive("std_ratio", std_ratio)
    n = xyz.shape[0]
    if n < 2:  # open3d: std = sqrt(0 / 0), so nothing passes the threshold
        return torch.zeros(n, dtype=torch.bool, device=points.device)
    dist, _ = cKDTree(xyz).query(xyz, k=min(k, n))  # (N, k), the point itself first
    mean = dist.reshape(n, -1).mean(axis=1)  # (N,)
    positive = mean > 0
    cloud_mean = mean[positive].sum() / n
    std = np.sqrt(((mean[positive] - cloud_mean) ** 2).sum() / (n - 1))
    keep = positive & (mean < cloud_mean + ratio * std)
    return torch.from_numpy(keep).to(points.device)


def radius_inliers(points: Tensor, nb_points: int = 20, radius: float = 0.05) -> Tensor:
    """Which points open3d's ``remove_radius_outlier(nb_points, radius)`` keeps.

    open3d 0.20 (``PointCloud::RemoveRadiusOutliers``) keeps a point when more than
    ``nb_points`` points, the point itself included, lie strictly closer than ``radius`` (its
    radius search compares squared distances with ``<``): at least ``nb_points`` others. That is
    the same as the ``nb_points``-th nearest other point being closer than ``radius``, which a
    k-nearest search with ``k = nb_points + 1`` answers without listing every neighbour.

    Args:
        points: (N, 3) float points, metres (the search runs on the CPU in float64).
        nb_points: neighbours (besides the point) a point needs within ``radius``.
        radius: search radius in metres.

    Returns:
        (N,) bool, True = kept, on ``points``' device.

    Raises:
        InputError: points not (N, 3) or not finite, nb_points < 1, radius <= 0.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [2.5, 0, 0]])
        >>> radius_inliers(pts, nb_points=1, radius=1.0).tolist()  # 1.0 away is not closer than 1.0
        [False, False, True, True]
    """
    xyz = _xyz(points)
    k = _check_count("nb_points", nb_points)
    r = _check_positive("radius", radius)
    n = xyz.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.bool, device=points.device)
    # (N, k + 1), the point itself first; inf where fewer than k + 1 points lie within the bound
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1, distance_upper_bound=2.0 * r)
    keep = dist.reshape(n, -1)[:, k] < r
    return torch.from_numpy(keep).to(points.device)


def frame_dense_points(
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    *,
    max_z: float = 3.0,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
    nb_points: int = 20,
    radius: float = 0.05,
    depth_scale: float | None = None,
) -> Tensor:
    """One frame's share of the release's dense cloud: its raw depth as world points, cleaned.

    Every pixel with depth > 0 is unprojected in the release's float64 arithmetic
    (``ovmap.ops.lift.unproject_like_release``; with ``depth_scale`` the depth re-read as its
    uint16 PNG / 1000.0), points whose
    WORLD z exceeds ``max_z`` are cut (the release's ``points_world[:, 2] <= 3``: a height in a
    z-up scan, not a distance from the camera), then ``statistical_inliers`` and
    ``radius_inliers`` run in turn, each on what the previous step kept.

    Args:
        depth: (H, W) float metres, 0 = invalid.
        K: (3, 3) intrinsics of ``depth``.
        cam_to_world: (4, 4) camera-to-world, OpenCV axes, finite.
        max_z: largest world z kept, metres (``inf`` keeps every height).
        nb_neighbors, std_ratio: ``statistical_inliers``.
        nb_points, radius: ``radius_inliers``.
        depth_scale: the depth images' units per metre (ScanNet 1000); None = as given.

    Returns:
        (P, 3) float64 world points on the CPU, in pixel order (row by row).

    Raises:
        InputError: bad shapes, a non-finite pose, bad filter settings.

    Example:
        >>> K = torch.tensor([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]])
        >>> depth = torch.ones(32, 32); depth[0, 0] = 3.0  # a wall 1 m away, one flying pixel
        >>> points = frame_dense_points(depth, K, torch.eye(4), nb_points=5)
        >>> points.shape, float(points[:, 2].max())
        (torch.Size([1023, 3]), 1.0)
    """
    if depth.ndim != 2:
        raise InputError(f"depth must be (H, W); got {tuple(depth.shape)}")
    if K.shape != (3, 3) or cam_to_world.shape != (4, 4):
        raise InputError(
            f"K must be (3, 3) and cam_to_world (4, 4); got {tuple(K.shape)} and "
            f"{tuple(cam_to_world.shape)}"
        )
    if not bool(torch.isfinite(cam_to_world).all()):
        raise InputError("cam_to_world must be finite; got inf or NaN (an untracked frame?)")
    # a bad depth_scale is refused by ovmap.ops.depth.reread_depth
    xyz = unproject_like_release(depth[None], K, cam_to_world[None], depth_scale)[0]
    points = torch.from_numpy(xyz)  # (P0, 3) pixel order
    points = points[points[:, 2] <= max_z]
    points = points[statistical_inliers(points, nb_neighbors, std_ratio)]
    return points[radius_inliers(points, nb_points, radius)]


def fuse_dense_cloud(
    depths: Tensor | Sequence[Tensor],
    K: Tensor,
    cam_to_world: Tensor,
    scan_points: Tensor,
    *,
    max_z: float = 3.0,
    distance: float = 0.08,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
    nb_points: int = 20,
    radius: float = 0.05,
    depth_scale: float | None = None,
) -> Tensor:
    """The release's dense scene cloud: the frames' cleaned points, kept near the scan.

    Each frame goes through ``frame_dense_points``; the frames' points are concatenated and
    those farther than ``distance`` from their nearest scan point are dropped (kept when
    ``<= distance``, as the release's ``build_scene_point_cloud``). Which frames to pass is the
    caller's choice: the release passes every 10th of the frames it processes.

    Args:
        depths: (B, H, W) float metres, 0 = invalid, or a sequence of B (H_i, W_i) images.
        K: (B, 3, 3) or (3, 3) intrinsics of the depth images.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes, finite.
        scan_points: (N, 3) the scene cloud P (the release's pointcept ``coord``), metres.
        max_z: largest world z kept per frame, metres.
        distance: largest distance to the scan, metres.
        nb_neighbors, std_ratio, nb_points, radius: the per-frame outlier removals.
        depth_scale: the depth images' units per metre (``frame_dense_points``).

    Returns:
        (D, 3) float64 world points, frame by frame, on ``scan_points``' device.

    Raises:
        InputError: bad shapes, a non-finite pose (the message names the frame), bad settings.

    Example:
        >>> K = torch.tensor([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]])
        >>> poses = torch.eye(4).repeat(2, 1, 1); poses[1, 2, 3] = 1.0  # 2nd camera 1 m ahead
        >>> side = torch.linspace(-0.2, 0.2, 41)
        >>> xy = torch.stack(torch.meshgrid(side, side, indexing="ij"), -1).reshape(-1, 2)
        >>> scan = torch.cat([xy, torch.ones(len(xy), 1)], 1)  # the scan: a wall at z = 1 m
        >>> depth = torch.ones(2, 32, 32); depth[:, 0, 0] = 3.0  # walls 1 m away, flying pixels
        >>> fuse_dense_cloud(depth, K, poses, scan, nb_points=5).shape  # the 2nd wall is at z = 2
        torch.Size([1023, 3])
    """
    if isinstance(depths, Tensor) and depths.ndim != 3:
        raise InputError(f"depths must be (B, H, W) or B (H, W) images; got {tuple(depths.shape)}")
    b = len(depths)
    if cam_to_world.shape != (b, 4, 4):
        raise InputError(
            f"cam_to_world must be (B, 4, 4) with B = {b}; got {tuple(cam_to_world.shape)}"
        )
    if K.shape == (3, 3):
        K = K.expand(b, 3, 3)
    if K.shape != (b, 3, 3):
        raise InputError(f"K must be (3, 3) or (B, 3, 3) with B = {b}; got {tuple(K.shape)}")
    scan = _xyz(scan_points, "scan_points")
    limit = _check_positive("distance", distance)
    bad = [i for i in range(b) if not bool(torch.isfinite(cam_to_world[i]).all())]
    if bad:
        raise InputError(f"cam_to_world of frames {bad[:5]} is not finite (inf or NaN)")
    clouds = [
        frame_dense_points(
            depths[i],
            K[i],
            cam_to_world[i],
            max_z=max_z,
            nb_neighbors=nb_neighbors,
            std_ratio=std_ratio,
            nb_points=nb_points,
            radius=radius,
            depth_scale=depth_scale,
        )
        for i in range(b)
    ]
    dense = torch.cat(clouds) if clouds else torch.zeros(0, 3, dtype=torch.float64)  # (D0, 3)
    if dense.shape[0] and scan.shape[0]:
        near, _ = cKDTree(scan).query(dense.numpy(), k=1, distance_upper_bound=2.0 * limit)
        dense = dense[torch.from_numpy(near <= limit)]
    elif not scan.shape[0]:
        dense = dense[:0]
    return dense.to(scan_points.device)


def render_points_one_pixel(
    points: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    image_size: tuple[int, int],
    chunk: int = 1 << 21,
) -> Tensor:
    """A z-buffer of one pixel per point: the release's ``render_point_cloud_to_depth_image``.

    Each point goes to camera coordinates through the inverted pose (homogeneous, divided by
    w as the release does), then through K; a point with camera z > 0 lands on pixel
    ``(round(u), round(v))``, rounding half to even (Python's and numba's ``round``, which the
    release's ``int(round(u))`` uses), and counts when ``0 <= x < W`` and ``0 <= y < H``; the
    nearest z wins a pixel. No splat, no near plane: a pixel no point lands on stays 0.
    Everything runs in float64 on ``points``' device.

    Args:
        points: (P, 3) float world points, metres.
        K: (B, 3, 3) or (3, 3) intrinsics of the depth images.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes, finite.
        image_size: (H, W) of the depth images.
        chunk: points transformed at a time (bounds the temporaries; the result is the same).

    Returns:
        (B, H, W) float64 metres, 0 where no point lands.

    Raises:
        InputError: bad shapes or sizes, a non-finite pose.

    Example:
        >>> K = torch.tensor([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
        >>> pts = torch.tensor([[0.0, 0, 2], [0.0, 0, 1], [0.25, 0, 2]])  # u = 2, 2, 3.25
        >>> render_points_one_pixel(pts, K, torch.eye(4)[None], (5, 5))[0, 2].tolist()
        [0.0, 0.0, 1.0, 2.0, 0.0]
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (P, 3); got {tuple(points.shape)}")
    if cam_to_world.ndim != 3 or cam_to_world.shape[1:] != (4, 4):
        raise InputError(f"cam_to_world must be (B, 4, 4); got {tuple(cam_to_world.shape)}")
    b = cam_to_world.shape[0]
    if K.shape == (3, 3):
        K = K.expand(b, 3, 3)
    if K.shape != (b, 3, 3):
        raise InputError(f"K must be (3, 3) or (B, 3, 3) with B = {b}; got {tuple(K.shape)}")
    h, w = (int(s) for s in image_size)
    if h < 1 or w < 1:
        raise InputError(f"image_size must be positive (H, W); got {tuple(image_size)}")
    chunk = _check_count("chunk", chunk)
    device = points.device
    c2w = cam_to_world.to(device=device, dtype=torch.float64)
    if not bool(torch.isfinite(c2w).all()):
        bad = torch.nonzero(~torch.isfinite(c2w).flatten(1).all(1)).flatten().tolist()
        raise InputError(f"cam_to_world of frames {bad[:5]} is not finite (inf or NaN)")
    # numpy float64 in the release's order (np.linalg.inv, np.dot with the transposes), so z
    # comes out bit for bit and its later truncation to whole mm flips no pixel
    world_to_cam = np.linalg.inv(c2w.cpu().numpy())  # (B, 4, 4)
    Kn = K.detach().cpu().numpy().astype(np.float64)
    out = torch.full((b, h * w), torch.inf, dtype=torch.float64, device=device)
    for start in range(0, points.shape[0], chunk):  # bounded temporaries for dense clouds
        part = points[start : start + chunk].detach().cpu().numpy().astype(np.float64)  # (C, 3)
        homo = np.hstack([part, np.ones((part.shape[0], 1))])  # (C, 4)
        for i in range(b):
            cam_h = np.dot(homo, world_to_cam[i].T)  # (C, 4)
            image = np.dot(cam_h[:, :3] / cam_h[:, [3]], Kn[i].T)  # (C, 3)
            image = torch.from_numpy(image).to(device)
            z = image[:, 2]
            u = torch.round(image[:, 0] / z)  # half to even, as Python's round
            v = torch.round(image[:, 1] / z)
            hit = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # NaN and inf fail too
            pixel = v[hit].long() * w + u[hit].long()  # (C',)
            out[i].scatter_reduce_(0, pixel, z[hit], reduce="amin")
    out[torch.isinf(out)] = 0.0
    return out.reshape(b, h, w)


def round_depth_mm(depth: Tensor) -> Tensor:
    """Depth truncated to whole millimetres, as the release's synthetic-depth cache stores it.

    The release writes a render as ``(depth * 1000).astype(np.uint16)`` (a PNG) and reads it
    back ``/ 1000.0`` on later runs; its first run uses the unrounded render. The product is
    formed in float64 and truncated (depth >= 0, so floor); depths beyond 65.535 m, which the
    uint16 cast would wrap, are truncated like the others.

    Args:
        depth: (...) float metres, 0 = invalid.

    Returns:
        (...) like ``depth`` (dtype and device), whole millimetres.

    Example:
        >>> round_depth_mm(torch.tensor([1.2349, 0.0, 2.0001], dtype=torch.float64)).tolist()
        [1.234, 0.0, 2.0]
    """
    return (torch.floor(depth.to(torch.float64) * 1000.0) / 1000.0).to(depth.dtype)
