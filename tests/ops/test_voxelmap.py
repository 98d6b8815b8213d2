"""VoxelCloud (ovmap.ops.voxelmap): the cloud live mapping grows from depth frames."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from ovmap.errors import InputError
from ovmap.ops.voxelmap import VoxelCloud, voxel_keys
from ovmap.synthetic import make_synthetic_scene

K = torch.tensor([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])


def _wall(depth_m=2.0, h=48, w=64):
    return torch.full((h, w), depth_m)


def test_points_are_voxel_means_and_ids_stay_as_the_cloud_grows():
    cloud = VoxelCloud(voxel=0.05, stride=1, max_depth=5.0)
    first = cloud.integrate(_wall(), K, torch.eye(4))
    pts0 = cloud.points.clone()
    assert first == cloud.num_points > 0
    # every sample lies on the plane z = 2, so every mean does too, inside its own voxel
    assert torch.allclose(pts0[:, 2], torch.full((first,), 2.0))
    keys = voxel_keys(pts0.double(), 0.05)
    assert keys.unique().numel() == first  # one point per voxel
    # the same view again adds samples, not points, and moves no point
    assert cloud.integrate(_wall(), K, torch.eye(4)) == 0
    assert torch.allclose(cloud.points, pts0, atol=1e-6)
    # a camera moved sideways: the old points keep their ids (rows), new ones come after
    pose = torch.eye(4)
    pose[0, 3] = 1.0
    new = cloud.integrate(_wall(), K, pose)
    assert new > 0 and cloud.num_points == first + new
    torch.testing.assert_close(cloud.points[:first, 2], pts0[:, 2])
    old_x = cloud.points[:first, 0]
    assert bool((old_x >= pts0[:, 0] - 0.05).all())  # shared voxels' means move within a voxel
    assert cloud.counts.sum().item() == 3 * 48 * 64


def test_stride_max_depth_and_invalid_pixels():
    depth = _wall()
    depth[:, :32] = 0  # invalid
    depth[:10, 32:] = 9.0  # beyond max_depth
    depth[10, 40] = float("nan")
    cloud = VoxelCloud(voxel=0.01, stride=2, max_depth=4.0)
    cloud.integrate(depth, K, torch.eye(4))
    samples = ((depth[::2, ::2] > 0) & (depth[::2, ::2] <= 4)).sum().item()
    assert cloud.counts.sum().item() == samples
    assert float(cloud.points[:, 0].min()) > -0.01  # the left half (u < 32) was invalid
    assert cloud.integrate(torch.zeros(48, 64), K, torch.eye(4)) == 0


def test_colour_is_sampled_through_the_colour_intrinsics_and_view_dirs_face_the_camera():
    h, w = 48, 64
    rgb = torch.zeros(2 * h, 2 * w, 3, dtype=torch.uint8)
    rgb[:, w:] = torch.tensor([200, 10, 30], dtype=torch.uint8)  # right half of the colour image
    rgb_K = K.clone()
    rgb_K[:2] *= 2
    rgb_K[0, 2], rgb_K[1, 2] = 63.5, 47.5  # pixel centres kept aligned
    cloud = VoxelCloud(voxel=0.02, stride=1)
    cloud.integrate(_wall(), K, torch.eye(4), rgb, rgb_K)
    right = cloud.points[:, 0] > 0.03
    left = cloud.points[:, 0] < -0.03
    assert (cloud.colors[right] == torch.tensor([200, 10, 30], dtype=torch.uint8)).all()
    assert (cloud.colors[left] == 0).all()
    dirs = torch.nn.functional.normalize(cloud.view_dirs, dim=1)
    expect = torch.nn.functional.normalize(-cloud.points, dim=1)  # the camera is at the origin
    assert float((dirs * expect).sum(1).min()) > 0.999


def test_a_synthetic_room_grows_onto_its_surfaces():
    scene = make_synthetic_scene("tiny", seed=0, frames=6)
    cloud = VoxelCloud(voxel=0.02, stride=2)
    sizes = []
    for f in scene.frames:
        cloud.integrate(f.depth, f.K, f.cam_to_world, f.rgb, f.rgb_K)
        sizes.append(cloud.num_points)
    assert sizes == sorted(sizes) and sizes[0] > 1000
    d, _ = cKDTree(scene.points.numpy()).query(cloud.points.numpy())
    # the preset's depth noise (σ = 2 mm · z²) and 2 cm voxels: most points within a voxel
    assert np.percentile(d, 90) < 0.02 and np.percentile(d, 99) < 0.05
    assert cloud.nbytes() > 0


def test_bad_arguments_and_far_points():
    with pytest.raises(InputError, match="voxel"):
        VoxelCloud(voxel=0)
    with pytest.raises(InputError, match="stride"):
        VoxelCloud(stride=0)
    with pytest.raises(InputError, match="max_depth"):
        VoxelCloud(max_depth=-1)
    pose = torch.eye(4)
    pose[0, 3] = 1e6  # a pose in millimetres
    with pytest.raises(InputError, match="from the world origin"):
        VoxelCloud(max_depth=math.inf).integrate(_wall(), K, pose)
