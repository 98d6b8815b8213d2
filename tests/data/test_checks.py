"""Geometry is checked before it is used: intrinsics, image sizes and poses, in every loader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from ovmap.data.checks import check_cameras, check_intrinsics, pose_problem
from ovmap.data.folder import FolderDataset
from ovmap.data.replica import ReplicaDataset
from ovmap.data.scannet import ScanNetDataset
from ovmap.data.types import Frame, ListFrameSource
from ovmap.errors import InputError
from ovmap.testing import write_folder_scene, write_replica_scene, write_scannet_scene

K640 = torch.tensor([[577.6, 0, 318.9], [0, 577.6, 242.7], [0, 0, 1.0]])  # ScanNet's depth K


@pytest.mark.parametrize(
    "K, size, match",
    [
        (torch.tensor([[0.0, 0, 318.9], [0, 0.0, 242.7], [0, 0, 1]]), None, "fx = 0, fy = 0"),
        (torch.tensor([[500.0, 0, 318.9], [0, -5.0, 242.7], [0, 0, 1]]), None, "fy = -5"),
        (torch.tensor([[math.nan, 0, 318.9], [0, 500, 242.7], [0, 0, 1]]), None, "finite"),
        (torch.tensor([[math.inf, 0, 318.9], [0, 500, 242.7], [0, 0, 1]]), None, "finite"),
        (torch.tensor([[500.0, 0, 318.9], [0, 500, 242.7], [0, 0, 2]]), None, "pinhole"),
        (K640, (240, 320), r"\(318.9, 242.7\) .* outside the 320×240"),
        (torch.tensor([[500.0, 0, 300], [0, 500, 20], [0, 0, 1]]), (480, 640), "far from"),
    ],
)
def test_bad_intrinsics_name_the_file_and_the_numbers(K, size, match):
    with pytest.raises(InputError, match=match) as exc:
        check_intrinsics(K, size, "scene/intrinsic_depth.txt", "depth intrinsics")
    assert str(exc.value).startswith("scene/intrinsic_depth.txt: ")


def test_good_intrinsics_pass():
    check_intrinsics(K640, (480, 640), "k.txt")
    check_intrinsics(K640.numpy(), None, None)


def _rot(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [1.0, 2.0, 0.5]
    return pose


def test_pose_problems():
    assert pose_problem(_rot(30)) is None
    noisy = _rot(30)
    noisy[:3, :3] += 1e-5  # text poses rounded to a few decimals
    assert pose_problem(noisy) is None
    scaled = _rot(30)
    scaled[:3, :3] *= 2
    assert "not orthonormal" in pose_problem(scaled)
    mirrored = _rot(30)
    mirrored[:3, 0] *= -1
    assert "det(R) = -1" in pose_problem(mirrored)
    row = _rot(30)
    row[3, 0] = 0.5
    assert "last row must be 0 0 0 1" in pose_problem(row)
    sheared = _rot(0)
    sheared[0, 1] = 0.2
    assert "not orthonormal" in pose_problem(sheared)
    assert pose_problem(np.full((4, 4), np.inf)) == "pose holds inf/NaN"


def _frame(pose: torch.Tensor, K: torch.Tensor, index: int = 0) -> Frame:
    return Frame(
        rgb=torch.zeros(6, 8, 3, dtype=torch.uint8),
        depth=torch.ones(6, 8),
        K=K,
        cam_to_world=pose,
        index=index,
    )


def test_check_cameras_of_any_frame_source():
    K = torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    good = torch.from_numpy(_rot(10)).float()
    bad = good.clone()
    bad[:3, :3] *= 2
    check_cameras(ListFrameSource([_frame(good, K)]), "scene x")
    with pytest.raises(InputError, match="scene x: frame 1: pose is not a rigid"):
        check_cameras(ListFrameSource([_frame(good, K), _frame(bad, K, 1)]), "scene x")
    zero = K.clone()
    zero[0, 0] = 0
    with pytest.raises(InputError, match="scene x: frame 0: intrinsics: focal lengths"):
        check_cameras(ListFrameSource([_frame(good, zero)]), "scene x")


# ----- the loaders ------------------------------------------------------------------------------
@pytest.fixture
def scannet_root(tmp_path):
    from tests.data.test_scannet import _small_scene

    write_scannet_scene(_small_scene(), tmp_path)
    return tmp_path, tmp_path / "scans" / "scene0000_00"


def _load(root):
    return ScanNetDataset(str(root), frame_stride=1).load_scene("scene0000_00")


def _halve_depth(scene_dir):
    for p in (scene_dir / "depth").glob("*.png"):
        Image.fromarray(np.zeros((3, 4), np.uint16) + 1500).save(p)


def test_scannet_depth_of_half_size_against_scene_txt(scannet_root):
    root, scene_dir = scannet_root
    _halve_depth(scene_dir)
    with pytest.raises(InputError, match=r"depth image is 4×3 \(W×H\) but scene0000_00.txt") as exc:
        _load(root)
    assert str(scene_dir / "depth" / "0.png") in str(exc.value)


def test_scannet_depth_of_half_size_without_scene_txt(scannet_root):
    root, scene_dir = scannet_root
    _halve_depth(scene_dir)
    (scene_dir / "scene0000_00.txt").unlink()
    with pytest.raises(InputError, match=r"principal point \(3.5, 2.5\)") as exc:
        _load(root)
    assert str(scene_dir / "intrinsic" / "intrinsic_depth.txt") in str(exc.value)


def test_scannet_zero_focal_length(scannet_root):
    root, scene_dir = scannet_root
    path = scene_dir / "intrinsic" / "intrinsic_depth.txt"
    path.write_text("0 0 3.5 0\n0 0 2.5 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="fx = 0, fy = 0") as exc:
        _load(root)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("scale, match", [(2.0, "not orthonormal"), (-1.0, "det")])
def test_scannet_non_rigid_pose_names_its_file(scannet_root, scale, match):
    root, scene_dir = scannet_root
    path = scene_dir / "pose" / "2.txt"
    pose = np.loadtxt(path)
    pose[:3, :3] *= scale
    np.savetxt(path, pose)
    with pytest.raises(InputError, match=match) as exc:
        _load(root)
    assert str(path) in str(exc.value)


def test_scannet_one_frame_of_another_size_names_its_file(scannet_root):
    root, scene_dir = scannet_root
    Image.fromarray(np.zeros((5, 8), np.uint16)).save(scene_dir / "depth" / "2.png")
    scene = _load(root)
    scene.frames[1]
    with pytest.raises(InputError, match=r"8×5 \(W×H\) but the scene's first depth image") as exc:
        scene.frames[2]
    assert str(scene_dir / "depth" / "2.png") in str(exc.value)


def test_folder_intrinsics_checked_against_the_images(tmp_path):
    from tests.data.test_scannet import _small_scene

    folder = write_folder_scene(_small_scene(), tmp_path / "s")
    path = folder / "intrinsics.json"
    K = json.loads(path.read_text())["K"]
    path.write_text(json.dumps({"K": K, "width": 16, "height": 12}))
    with pytest.raises(InputError, match="says 16×12") as exc:
        FolderDataset(str(folder)).load_scene("s")
    assert "depth/000000.png" in str(exc.value)
    K[0][2] = 40.0
    path.write_text(json.dumps({"K": K}))
    with pytest.raises(InputError, match="principal point") as exc:
        FolderDataset(str(folder)).load_scene("s")
    assert str(path) in str(exc.value)


def test_folder_scaled_pose_names_its_file(tmp_path):
    from tests.data.test_scannet import _small_scene

    folder = write_folder_scene(_small_scene(), tmp_path / "s")
    path = folder / "poses" / "000001.txt"
    pose = np.loadtxt(path)
    pose[:3, :3] *= 2
    np.savetxt(path, pose)
    with pytest.raises(InputError, match="not orthonormal") as exc:
        FolderDataset(str(folder)).load_scene("s")
    assert str(path) in str(exc.value)


def test_replica_configured_intrinsics_checked(tmp_path):
    from tests.data.test_scannet import _small_scene

    write_replica_scene(_small_scene(), tmp_path, name="office0")
    size = {"width": 8, "height": 6, "cx": 3.5, "cy": 2.5}
    with pytest.raises(InputError, match="fx = 0"):
        ReplicaDataset(str(tmp_path), fx=0.0, fy=10.0, **size).load_scene("office0")
    with pytest.raises(InputError, match=r"principal point \(7.5, 2.5\) .* of the 8×6"):
        ReplicaDataset(str(tmp_path), fx=10.0, fy=10.0, **(size | {"cx": 7.5})).load_scene(
            "office0"
        )


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 0, -1000, "1000", True])
def test_depth_scale_is_refused_naming_the_option(bad):
    from ovmap.data.checks import check_depth_scale

    with pytest.raises(InputError, match=r"^dataset\.depth_scale must be a finite number > 0"):
        check_depth_scale(bad)


def test_a_ply_with_a_nan_vertex_names_the_file(tmp_path):
    from ovmap.data.plyio import read_ply, write_ply

    points = torch.rand(10, 3)
    points[3, 2] = float("nan")
    path = tmp_path / "mesh.ply"
    write_ply(path, points, torch.zeros(10, 3, dtype=torch.uint8), None)
    with pytest.raises(InputError, match=r"mesh\.ply: 1 of 10 vertices .*NaN.*vertex 3"):
        read_ply(path)


def test_every_depth_image_all_zero_names_the_folder(tmp_path):
    from ovmap.data.imageio import ZeroDepthWatch

    watch = ZeroDepthWatch(tmp_path / "depth", 3)
    watch.saw(0, np.zeros((4, 5), np.float32))
    watch.saw(1, np.ones((4, 5), np.float32))  # one frame with depth: never an error
    watch.saw(2, np.zeros((4, 5), np.float32))
    watch = ZeroDepthWatch(tmp_path / "depth", 2)
    watch.saw(0, torch.zeros(4, 5))
    with pytest.raises(InputError, match=r"depth: every one of the 2 depth images is all zero"):
        watch.saw(1, torch.zeros(4, 5))
