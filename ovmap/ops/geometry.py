"""Mesh geometry helpers: face and vertex normals."""

from __future__ import annotations

import torch
from torch import Tensor

from ovmap.ops.scatter import scatter_sum


def face_normals(points: Tensor, faces: Tensor, unit: bool = True) -> Tensor:
    """(F, 3) normals of triangles (right-hand rule over the face's vertex order).

    Args:
        points: (N, 3) vertices.
        faces: (F, 3) int64 triangles.
        unit: normalise to length 1 (degenerate faces stay 0); else length = 2 × area.

    Example:
        >>> face_normals(torch.eye(3), torch.tensor([[0, 1, 2]])).tolist()
        [[0.5773502588272095, 0.5773502588272095, 0.5773502588272095]]
    """
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    n = torch.linalg.cross(b - a, c - a)
    return torch.nn.functional.normalize(n, dim=1) if unit else n


def vertex_normals(points: Tensor, faces: Tensor) -> Tensor:
    """(N, 3) unit vertex normals: area-weighted sum of incident face normals (0 if isolated).

    Example:
        >>> vertex_normals(torch.eye(3), torch.tensor([[0, 1, 2]]))[0].tolist()
        [0.5773502588272095, 0.5773502588272095, 0.5773502588272095]
    """
    n = face_normals(points, faces, unit=False)  # (F, 3), length ∝ area
    acc = scatter_sum(n.repeat_interleave(3, dim=0), faces.reshape(-1), points.shape[0])
    return torch.nn.functional.normalize(acc, dim=1)
