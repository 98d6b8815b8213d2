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
