"""TSDF fusion as an op: frames that are plain tensors (no dataset types), a wall at known depth,
colour sampling through a homography against a per-pixel loop, and the no-surface error."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.tsdf import FusedMesh, _color_at_depth_pixels, fuse_tsdf

H, W = 24, 32
K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])


class PlainFrame(NamedTuple):
    rgb: Tensor
    depth: Tensor
    K: Tensor
    rgb_K: Tensor | None
    cam_to_world: Tensor


def _wall_frame(x: float, z: float = 1.0) -> PlainFrame:
    """A camera at (x, 0, 0) looking down +z at a fronto-parallel red wall ``z`` metres away."""
    pose = torch.eye(4)
    pose[0, 3] = x
    rgb = torch.zeros(H, W, 3, dtype=torch.uint8)
    rgb[..., 0] = 200
    return PlainFrame(rgb, torch.full((H, W), z), K, None, pose)


def test_wall_fuses_to_a_plane_at_its_depth():
    mesh = fuse_tsdf([_wall_frame(0.0), _wall_frame(0.05)], voxel=0.02, trunc=0.06, max_depth=3)
    assert isinstance(mesh, FusedMesh)
    assert mesh.points.dtype == torch.float32 and mesh.points.shape[1] == 3
    assert mesh.faces.dtype == torch.int64 and mesh.faces.shape[1] == 3
    assert mesh.colors.dtype == torch.uint8 and mesh.colors.shape == mesh.points.shape
    assert len(mesh.points) > 0 and len(mesh.faces) > 0
    assert torch.allclose(mesh.points[:, 2], torch.tensor(1.0), atol=0.02)
    assert (mesh.colors[:, 0].float() - 200).abs().max() <= 3 and mesh.colors[:, 1:].max() <= 3


def test_no_valid_depth_is_an_input_error():
    blank = _wall_frame(0.0)._replace(depth=torch.zeros(H, W))
    with pytest.raises(InputError, match="no surface"):
        fuse_tsdf([blank], voxel=0.02, trunc=0.06, max_depth=3)


def test_color_at_depth_pixels_matches_a_per_pixel_loop():
    """Oracle: map each depth pixel through ``H`` and round, written as a loop."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    Hm = torch.tensor([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    Hm[0, 2] = 3.25  # shifted right: the last depth column (u = 31 → 65) falls outside
    h, w = 24, 32
    expected = np.zeros((h, w, 3), np.uint8)
    for v in range(h):
        for u in range(w):
            x, y, s = (Hm.numpy() @ np.array([u, v, 1.0])).tolist()
            uc, vc = round(x / s), round(y / s)
            if 0 <= uc < 64 and 0 <= vc < 48:
                expected[v, u] = rgb[vc, uc]
    got = _color_at_depth_pixels(rgb, Hm, h, w)
    np.testing.assert_array_equal(got, expected)
    assert (got[:, -1] == 0).all() and (got[:, :-1].sum(-1) > 0).all()
