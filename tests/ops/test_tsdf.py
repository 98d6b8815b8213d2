"""TSDF fusion as an op: frames that are plain tensors (no dataset types), a wall at known depth,
colour sampling through a homography against a per-pixel loop, the no-surface error, and the
mesh that grows frame by frame (``TSDFMesh``, live mapping's)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.tsdf import FusedMesh, TSDFMesh, _color_at_depth_pixels, fuse_tsdf, fuse_tsdf_blocks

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


def _tilted_frames() -> list[PlainFrame]:
    """Three views of a red plane turned about y, 1.0–1.3 m away."""
    depth = 1.0 + 0.01 * torch.arange(float(W)).expand(H, W)
    return [_wall_frame(x)._replace(depth=depth.clone()) for x in (0.0, 0.02, 0.04)]


def test_grown_mesh_extracted_any_time_is_the_fused_mesh_of_the_frames_so_far():
    """Consistency: integrating frame by frame and extracting after each is, at every step,
    ``fuse_tsdf_blocks`` of the same prefix (array for array)."""
    frames = _tilted_frames()
    volume = TSDFMesh(voxel=0.02, trunc=0.06, max_depth=3.0, stride=1)
    for t, f in enumerate(frames):
        volume.integrate(f.depth, f.K, f.cam_to_world, f.rgb, f.rgb_K)
        grown = volume.extract()
        fused = fuse_tsdf_blocks(frames[: t + 1], 0.02, 0.06, 3.0)
        assert all(torch.equal(a, b) for a, b in zip(grown, fused))
    assert volume.num_frames == 3 and volume.nbytes() == volume.num_blocks * 8**3 * 20


def test_strided_depth_keeps_the_surface_and_colour():
    """Every 2nd row and column with the intrinsics scaled: the wall stays at its depth (within
    half a voxel) and keeps its colour, from a quarter of the pixels."""
    f = _wall_frame(0.0, z=1.2)
    f = f._replace(
        depth=torch.full((2 * H, 2 * W), 1.2),
        K=torch.tensor([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]),
        rgb=torch.full((2 * H, 2 * W, 3), 60, dtype=torch.uint8),
    )
    full, half = TSDFMesh(stride=1), TSDFMesh(stride=2)
    for v in (full, half):
        v.integrate(f.depth, f.K, f.cam_to_world, f.rgb)
    a, b = full.extract(), half.extract()
    assert float((b.points[:, 2] - 1.2).abs().max()) < 0.01
    assert (b.colors.int() - 60).abs().max() <= 1
    # the same wall: the strided mesh's extent is the full one's within a voxel
    assert float((a.points.min(0).values - b.points.min(0).values).abs().max()) <= 0.02 + 1e-6
    assert float((a.points.max(0).values - b.points.max(0).values).abs().max()) <= 0.02 + 1e-6


def test_grown_mesh_bad_arguments_and_no_surface():
    with pytest.raises(InputError, match="voxel must be <= its trunc"):
        TSDFMesh(voxel=0.05, trunc=0.02)
    with pytest.raises(InputError, match="stride must be an int >= 1"):
        TSDFMesh(stride=0)
    with pytest.raises(InputError, match="block_count"):
        TSDFMesh(block_count=0)
    volume = TSDFMesh()
    with pytest.raises(InputError, match="no surface"):
        volume.extract()
    volume.integrate(torch.zeros(H, W), K, torch.eye(4))  # no valid depth: skipped
    assert volume.num_frames == 0
    with pytest.raises(InputError, match=r"depth \(H, W\)"):
        volume.integrate(torch.ones(1, H, W), K, torch.eye(4))


def test_row_order_is_numpys_lexsort():
    """The canonical order's fast row sort equals ``np.lexsort`` of the columns on rows with
    many ties (both zeros included), floats and ints."""
    from ovmap.ops.tsdf import _lexsort_rows

    rng = np.random.default_rng(1)
    for dtype in (np.float32, np.int64, np.int32):
        rows = rng.integers(0, 40, (4000, 3)).astype(dtype)
        if dtype is np.float32:
            rows[::7, 0], rows[::11, 1] = -0.0, 0.0
        want = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
        assert np.array_equal(_lexsort_rows(rows), want)
    big = rng.integers(0, 1 << 22, (500, 3))  # beyond the key's 21 bits: lexsort itself
    assert np.array_equal(_lexsort_rows(big), np.lexsort((big[:, 2], big[:, 1], big[:, 0])))


def test_row_order_of_negative_and_spread_floats_and_unique_rows():
    """The float rows' key order (the bits, negatives flipped) equals ``np.lexsort`` on
    negative, tiny and huge values with -0.0 beside 0.0; ``_unique_rows`` equals the sorted
    distinct rows (``np.unique(axis=0)``), on the key path and beyond its 21 bits."""
    from ovmap.ops.tsdf import _lexsort_rows, _unique_rows

    rng = np.random.default_rng(2)
    for scale in (1e-6, 0.5, 1e6):
        rows = (rng.integers(-20, 20, (3000, 3)) * scale).astype(np.float32)
        rows[::5, 1] = -0.0
        rows[::9, 1] = 0.0
        want = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
        assert np.array_equal(_lexsort_rows(rows), want)
    for high in (50, 1 << 23):
        faces = rng.integers(0, high, (3000, 3))
        faces = np.concatenate([faces, faces[:400]])  # repeated rows
        assert np.array_equal(_unique_rows(faces), np.unique(faces, axis=0))
