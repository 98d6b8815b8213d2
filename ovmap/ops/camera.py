"""Camera geometry: the one place kornia is called (batched intrinsics, OpenCV axes)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from kornia.geometry.depth import depth_to_3d_v2
from kornia.geometry.linalg import inverse_transformation, transform_points
from torch import Tensor

from ovmap.errors import InputError


def _batched(K: Tensor, b: int) -> Tensor:
    if K.ndim == 2:
        K = K.unsqueeze(0).expand(b, 3, 3)
    if K.shape != (b, 3, 3):
        raise InputError(f"K must be (3, 3) or (B, 3, 3) with B = {b}; got {tuple(K.shape)}")
    return K


def unproject_depth(depth: Tensor, K: Tensor, cam_to_world: Tensor) -> Tensor:
    """Lifts depth images to world points.

    Args:
        depth: (B, H, W) float32 metres, 0 = invalid.
        K: (B, 3, 3) or (3, 3) pixel intrinsics of ``depth``.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.

    Returns:
        (B, H, W, 3) world points; pixels with depth 0 come out at the camera centre and must be
        masked by the caller with ``depth > 0``.

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
        >>> unproject_depth(torch.ones(1, 3, 3), K, torch.eye(4)[None])[0, 1, 1].tolist()
        [0.0, 0.0, 1.0]
    """
    if depth.ndim != 3:
        raise InputError(f"depth must be (B, H, W); got {tuple(depth.shape)}")
    b, h, w = depth.shape
    if cam_to_world.shape != (b, 4, 4):
        raise InputError(
            f"cam_to_world must be (B, 4, 4) with B = {b}; got {tuple(cam_to_world.shape)}"
        )
    cam = depth_to_3d_v2(depth, _batched(K, b).to(depth.dtype))  # (B, H, W, 3)
    world = transform_points(cam_to_world.to(depth.dtype), cam.reshape(b, h * w, 3))
    return world.reshape(b, h, w, 3)


class Projection(NamedTuple):
    """Points seen from B cameras.

    Attributes:
        uv: (B, N, 2) float pixel coordinates (u = column, v = row).
        z: (B, N) depth along the optical axis in metres (<= 0 behind the camera).
    """

    uv: Tensor
    z: Tensor


def project_to_cameras(points: Tensor, K: Tensor, cam_to_world: Tensor) -> Projection:
    """Projects world points into B cameras.

    Args:
        points: (N, 3) world points in metres.
        K: (B, 3, 3) or (3, 3) pixel intrinsics.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.

    Returns:
        ``Projection`` with ``uv`` (B, N, 2) and ``z`` (B, N).

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
        >>> p = project_to_cameras(torch.tensor([[0.5, 0.0, 2.0]]), K, torch.eye(4)[None])
        >>> p.uv.tolist(), p.z.tolist()
        ([[[1.5, 1.0]]], [[2.0]])
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if cam_to_world.ndim != 3 or cam_to_world.shape[1:] != (4, 4):
        raise InputError(f"cam_to_world must be (B, 4, 4); got {tuple(cam_to_world.shape)}")
    b = cam_to_world.shape[0]
    world_to_cam = inverse_transformation(cam_to_world.to(points.dtype))  # (B, 4, 4)
    # One GEMM of the homogeneous points with every frame's 3×4 matrix K·[R|t] instead of kornia's
    # transform_points/project_points, whose eps-guarded homogeneous divisions cost ~5 ms per
    # frame at 150k points; same pinhole model (tested against kornia).
    Kb = _batched(K, b).to(points.dtype)
    P = torch.matmul(Kb, world_to_cam[:, :3, :])  # (B, 3, 4)
    homo = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)  # (N, 4)
    uvz = (
        (homo @ P.permute(2, 0, 1).reshape(4, 3 * b)).reshape(-1, b, 3).permute(1, 0, 2)
    )  # (B, N, 3)
    z = uvz[..., 2]  # K's last row is (0, 0, 1), so this is the camera z
    z_safe = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)  # no division by zero
    uv = uvz[..., :2] / z_safe.unsqueeze(-1)  # (B, N, 2)
    return Projection(uv=uv, z=z)


def points_near_frustum(
    points: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    image_size: tuple[int, int],
    depth_range: Tensor,
    margin: float,
) -> Tensor:
    """Which points lie within ``margin`` of each camera's pixel frustum (one GEMM).

    The frustum of a camera is the set of points whose pixel coordinates lie in
    ``[0, W-1] × [0, H-1]`` (the pixel centres) and whose depth lies in ``depth_range``. A point
    passes when its signed distance to each of the six bounding planes is at least ``-margin``,
    so every point within ``margin`` of a point inside the frustum passes (the test is
    conservative: a few points a little farther pass too, near the frustum's edges).

    Args:
        points: (N, 3) world points in metres.
        K: (B, 3, 3) or (3, 3) pixel intrinsics.
        cam_to_world: (B, 4, 4) camera-to-world, OpenCV axes.
        image_size: (H, W).
        depth_range: (B, 2) nearest and farthest camera depth of each frustum, metres.
        margin: metres a point may lie outside the frustum.

    Returns:
        (B, N) bool.

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [0, 0, 1]])
        >>> pts = torch.tensor([[0.0, 0, 1], [0.55, 0, 1], [0.8, 0, 1], [0, 0, 3]])  # edge: x = 0.5
        >>> points_near_frustum(pts, K, torch.eye(4)[None], (3, 3), torch.tensor([[0.5, 2.0]]), 0.1)
        tensor([[ True,  True, False, False]])
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if cam_to_world.ndim != 3 or cam_to_world.shape[1:] != (4, 4):
        raise InputError(f"cam_to_world must be (B, 4, 4); got {tuple(cam_to_world.shape)}")
    b = cam_to_world.shape[0]
    if depth_range.shape != (b, 2):
        raise InputError(f"depth_range must be (B, 2) with B = {b}; got {tuple(depth_range.shape)}")
    h, w = image_size
    Kb = _batched(K, b).to(points.dtype)
    k0, k1, k2 = Kb[:, 0], Kb[:, 1], Kb[:, 2]  # (B, 3); u·z = k0·p, v·z = k1·p, z = k2·p
    zero = torch.zeros_like(k2)
    z_axis = torch.stack([zero[:, 0], zero[:, 0], torch.ones_like(zero[:, 0])], dim=1)  # (B, 3)
    normals = torch.stack(
        [k0, (w - 1) * k2 - k0, k1, (h - 1) * k2 - k1, z_axis, -z_axis], dim=1
    )  # (B, 6, 3) inward normals in camera coordinates (u >= 0, u <= W-1, v ..., near, far)
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    offset = torch.zeros(b, 6, dtype=points.dtype, device=points.device)
    rng = depth_range.to(points.dtype)
    offset[:, 4], offset[:, 5] = -rng[:, 0], rng[:, 1]
    world_to_cam = inverse_transformation(cam_to_world.to(points.dtype))  # (B, 4, 4)
    planes = torch.matmul(normals, world_to_cam[:, :3, :])  # (B, 6, 4) planes in world coords
    planes[..., 3] += offset
    homo = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)  # (N, 4)
    dist = homo @ planes.reshape(b * 6, 4).T  # (N, 6B) signed distances, metres
    return (dist.reshape(-1, b, 6) >= -margin).all(dim=2).T  # (B, N)


def look_at(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """Camera-to-world pose (4, 4) of an OpenCV camera at ``eye`` looking at ``target``.

    ``up`` is the world up direction (default +Z); the camera's y axis points away from it.

    Example:
        >>> T = look_at(torch.tensor([0.0, -2, 0]), torch.zeros(3))
        >>> T[:3, 2].tolist()  # optical axis points at the target
        [0.0, 1.0, 0.0]
    """
    up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device) if up is None else up
    z = target - eye
    z = z / z.norm().clamp_min(1e-9)
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-6:  # looking straight along up: pick any horizontal x
        x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype, device=eye.device))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=eye.dtype, device=eye.device)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
