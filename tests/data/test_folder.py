"""FolderDataset: round trip of a synthetic scene through the own-RGB-D layout, TSDF mesh, errors."""

from __future__ import annotations

import json
import logging
import os
import shutil

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree

from ovmap.data.folder import TSDF_MESH, FolderDataset, read_intrinsics
from ovmap.data.imageio import scale_intrinsics, write_color
from ovmap.errors import InputError
from ovmap.synthetic import SensorArtefacts, make_synthetic_scene
from ovmap.testing import write_folder_scene

H, W = 48, 64
NFRAMES = 5


@pytest.fixture(scope="module")
def source():
    return make_synthetic_scene(
        "tiny", seed=0, artefacts=SensorArtefacts.none(), frames=NFRAMES, image_size=(H, W)
    )


@pytest.fixture(scope="module")
def written(source, tmp_path_factory):
    return write_folder_scene(source, tmp_path_factory.mktemp("folder") / "robot" / "scan1")


@pytest.fixture
def scene_dir(written, tmp_path):
    out = tmp_path / "robot" / "scan1"
    shutil.copytree(written, out)
    return out


def test_round_trip(source, written):
    ds = FolderDataset(str(written))  # root is the scene folder itself
    assert ds.scene_names() == ["scan1"]
    scene = ds.load_scene("scan1")
    assert scene.meta["mesh_source"] == "mesh" and scene.meta["root"] == str(written)
    assert torch.equal(scene.points, source.points) and torch.equal(scene.faces, source.faces)
    assert torch.equal(scene.frames.poses(), source.frames.poses())
    assert torch.equal(scene.frames.intrinsics(), source.frames.intrinsics())
    for i in range(NFRAMES):
        got, want = scene.frames[i], source.frames[i]
        assert got.name == f"{i:06d}" and got.rgb_K is None
        assert torch.equal(got.rgb, want.rgb)  # PNG: exact
        assert torch.equal(got.K, want.K) and torch.equal(got.cam_to_world, want.cam_to_world)
        assert (got.depth - want.depth).abs().max() <= 0.5e-3 + 1e-6


def test_root_of_scenes_and_stride(source, written):
    root = written.parent
    shutil.copytree(written, root / "scan2")
    ds = FolderDataset(str(root), frame_stride=2)
    assert ds.scene_names() == ["scan1", "scan2"]
    frames = ds.load_scene("scan2").frames
    assert [f.name for f in frames] == ["000000", "000002", "000004"]
    assert torch.equal(frames.poses(), source.frames.poses()[[0, 2, 4]])
    assert (
        len(FolderDataset(str(root), scenes=["scan1"], max_frames=2).load_scene("scan1").frames)
        == 2
    )
    with pytest.raises(InputError, match="unknown scene 'scan3'"):
        ds.load_scene("scan3")
    with pytest.raises(InputError, match="scan3"):
        FolderDataset(str(root), scenes=["scan3"])
    shutil.rmtree(root / "scan2")


def test_intrinsics_txt_and_json_forms(scene_dir, source):
    K = source.frames[0].K
    (scene_dir / "intrinsics.json").unlink()
    (scene_dir / "intrinsics.txt").write_text(
        "\n".join(" ".join(repr(float(v)) for v in row) for row in K.tolist())
    )
    assert torch.equal(read_intrinsics(scene_dir)[0], K)
    (scene_dir / "intrinsics.txt").unlink()
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    (scene_dir / "intrinsics.json").write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy}))
    assert torch.equal(read_intrinsics(scene_dir)[0], K)


def _upscale_colour(scene_dir):
    for p in (scene_dir / "color").iterdir():
        img = Image.open(p)
        img.resize((2 * W, 2 * H), Image.Resampling.BILINEAR).save(p)


def test_colour_of_another_size_scales_K(scene_dir, source):
    _upscale_colour(scene_dir)
    frame = FolderDataset(str(scene_dir)).load_scene("scan1").frames[0]
    assert frame.rgb.shape == (2 * H, 2 * W, 3) and frame.depth.shape == (H, W)
    assert torch.equal(frame.K, source.frames[0].K)
    assert torch.allclose(frame.rgb_K, scale_intrinsics(frame.K, (H, W), (2 * H, 2 * W)))
    assert float(frame.rgb_K[0, 2]) == pytest.approx((float(frame.K[0, 2]) + 0.5) * 2 - 0.5)


def test_colour_intrinsics_from_json(scene_dir, source):
    _upscale_colour(scene_dir)
    K = source.frames[0].K.tolist()
    color = {"fx": 500.0, "fy": 501.0, "cx": 63.0, "cy": 47.0}
    (scene_dir / "intrinsics.json").write_text(json.dumps({"K": K, "color": color}))
    frame = FolderDataset(str(scene_dir)).load_scene("scan1").frames[0]
    assert frame.rgb_K.tolist() == [[500.0, 0.0, 63.0], [0.0, 501.0, 47.0], [0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def tsdf_source():
    return make_synthetic_scene(
        "tiny", seed=0, artefacts=SensorArtefacts.none(), frames=20, image_size=(120, 160)
    )


def test_tsdf_mesh_built_cached_and_rebuilt(tsdf_source, tmp_path, caplog):
    folder = write_folder_scene(tsdf_source, tmp_path / "scan", write_scene_mesh=False)
    caplog.set_level(logging.INFO, logger="ovmap.data.folder")
    scene = FolderDataset(str(folder)).load_scene("scan")
    assert scene.meta["mesh_source"] == "tsdf" and (folder / TSDF_MESH).is_file()
    assert "fusing 20 frames by TSDF" in caplog.text
    assert scene.faces is not None and scene.points.shape[0] > 1000
    dist, _ = cKDTree(tsdf_source.points.numpy()).query(scene.points.numpy())
    assert np.median(dist) < 0.03
    assert scene.colors.float().std() > 5  # fused colour, not a constant

    mtime = (folder / TSDF_MESH).stat().st_mtime_ns
    caplog.clear()
    again = FolderDataset(str(folder)).load_scene("scan")
    assert again.meta["mesh_source"] == "tsdf-cached" and "reusing cached" in caplog.text
    assert (folder / TSDF_MESH).stat().st_mtime_ns == mtime
    assert torch.equal(again.points, scene.points) and torch.equal(again.faces, scene.faces)

    # a newer frame file or other parameters rebuild the cache
    # (age the cached mesh rather than date a frame in the future: the rebuilt mesh must end up
    # newer than every input, whatever the clock did meanwhile)
    pose = folder / "poses" / "000003.txt"
    old = pose.stat().st_mtime_ns - 10**10
    os.utime(folder / TSDF_MESH, ns=(old, old))
    assert FolderDataset(str(folder)).load_scene("scan").meta["mesh_source"] == "tsdf"
    assert FolderDataset(str(folder)).load_scene("scan").meta["mesh_source"] == "tsdf-cached"
    rebuilt = FolderDataset(str(folder), tsdf_voxel=0.04).load_scene("scan")
    assert rebuilt.meta["mesh_source"] == "tsdf"
    assert rebuilt.points.shape[0] < scene.points.shape[0]


def test_tsdf_with_colour_of_another_size(tsdf_source, tmp_path):
    folder = write_folder_scene(tsdf_source, tmp_path / "scan", write_scene_mesh=False)
    same = FolderDataset(str(folder), max_frames=6).load_scene("scan")
    for p in (folder / "color").iterdir():
        Image.open(p).resize((320, 240), Image.Resampling.BILINEAR).save(p)
    scene = FolderDataset(str(folder), max_frames=6).load_scene("scan")
    assert scene.frames[0].rgb_K is not None
    dist, nearest = cKDTree(same.points.numpy()).query(scene.points.numpy())
    assert np.median(dist) < 0.005  # same depth, same surface
    # colours sampled through rgb_K · K⁻¹ match those fused from the same-size colour
    colour_err = (scene.colors.float() - same.colors[nearest].float()).abs().median()
    assert colour_err < 8


def test_cloud_ply(scene_dir, source):
    from ovmap.data.imageio import write_mesh

    (scene_dir / "mesh.ply").unlink()
    write_mesh(scene_dir / "cloud.ply", source.points, source.colors)
    scene = FolderDataset(str(scene_dir)).load_scene("scan1")
    assert scene.faces is None and scene.meta["mesh_source"] == "cloud"
    assert torch.equal(scene.points, source.points) and torch.equal(scene.colors, source.colors)


@pytest.mark.parametrize(
    ("remove", "missing"),
    [("depth/000002.png", "depth/000002.png"), ("poses/000004.txt", "poses/000004.txt")],
)
def test_missing_stem(scene_dir, remove, missing):
    (scene_dir / remove).unlink()
    with pytest.raises(InputError, match="has no") as err:
        FolderDataset(str(scene_dir)).load_scene("scan1")
    assert str(scene_dir / missing) in str(err.value)


def test_extra_depth_without_colour(scene_dir):
    shutil.copy(scene_dir / "depth" / "000000.png", scene_dir / "depth" / "000099.png")
    with pytest.raises(InputError, match=r"color/000099\.jpg\|\.png.*frame '000099' has no color"):
        FolderDataset(str(scene_dir)).load_scene("scan1")


def test_bad_pose_file(scene_dir):
    (scene_dir / "poses" / "000001.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match=r"000001\.txt: pose file must hold 16 numbers"):
        FolderDataset(str(scene_dir)).load_scene("scan1")
    (scene_dir / "poses" / "000001.txt").write_text("1 0 0 -inf\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"000001\.txt: pose: pose holds non-finite"):
        FolderDataset(str(scene_dir)).load_scene("scan1")


def test_intrinsics_errors(scene_dir):
    (scene_dir / "intrinsics.json").write_text('{"fx": 1}')
    with pytest.raises(InputError, match=r"intrinsics\.json: intrinsics must be"):
        FolderDataset(str(scene_dir)).load_scene("scan1")
    (scene_dir / "intrinsics.json").write_text("{oops")
    with pytest.raises(InputError, match=r"intrinsics\.json: not valid JSON"):
        FolderDataset(str(scene_dir)).load_scene("scan1")
    (scene_dir / "intrinsics.json").unlink()
    with pytest.raises(InputError, match=r"no intrinsics\.txt or intrinsics\.json"):
        FolderDataset(str(scene_dir)).load_scene("scan1")


def test_frame_of_another_size(scene_dir):
    write_color(scene_dir / "color" / "000003.png", np.zeros((H, W + 1, 3), np.uint8))
    frames = FolderDataset(str(scene_dir)).load_scene("scan1").frames
    with pytest.raises(InputError, match=r"000003\.png: colour image is 65×48"):
        frames[3]


def test_no_scene(tmp_path):
    with pytest.raises(InputError, match="no scene found") as err:
        FolderDataset(str(tmp_path))
    assert str(tmp_path) in str(err.value)
