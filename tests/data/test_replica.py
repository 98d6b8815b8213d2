"""ReplicaDataset: round trip of a synthetic scene through the NICE-SLAM layout, and its errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ovmap.data.imageio import write_color, write_depth
from ovmap.data.replica import ReplicaDataset
from ovmap.errors import InputError
from ovmap.synthetic import SensorArtefacts, make_synthetic_scene
from ovmap.testing import write_replica_scene

H, W = 48, 64
NFRAMES = 6


@pytest.fixture(scope="module")
def source():
    return make_synthetic_scene(
        "tiny", seed=0, artefacts=SensorArtefacts.none(), frames=NFRAMES, image_size=(H, W)
    )


@pytest.fixture(scope="module")
def written(source, tmp_path_factory):
    root = tmp_path_factory.mktemp("replica")
    write_replica_scene(source, root, name="office0")
    return root


@pytest.fixture
def root(written, tmp_path):
    """A fresh, writable copy of the written dataset per test."""
    out = tmp_path / "replica"
    shutil.copytree(written, out)
    return out


@pytest.fixture
def intr(source):
    K = source.frames[0].K
    return dict(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))


def test_round_trip(source, written, intr):
    ds = ReplicaDataset(str(written), width=W, height=H, frame_stride=1, **intr)
    assert ds.scene_names() == ["office0"]  # default: the protocol scenes present
    scene = ds.load_scene("office0")
    assert scene.meta["root"] == str(written / "office0")
    assert torch.equal(scene.points, source.points)
    assert torch.equal(scene.faces, source.faces)
    assert torch.equal(scene.colors, source.colors)
    assert torch.equal(scene.gt.instance_ids, source.gt.instance_ids)
    assert len(scene.frames) == NFRAMES
    assert torch.equal(scene.frames.poses(), source.frames.poses())
    assert torch.equal(scene.frames.intrinsics()[0], source.frames[0].K)
    for i in (0, NFRAMES - 1):
        got, want = scene.frames[i], source.frames[i]
        assert got.name == f"frame{i:06d}" and got.index == i and got.rgb_K is None
        assert torch.equal(got.cam_to_world, want.cam_to_world)
        assert torch.equal(got.K, want.K)
        assert (got.depth - want.depth).abs().max() <= 0.5 / 6553.5 + 1e-6
        assert torch.equal(got.depth == 0, want.depth == 0)
        diff = (got.rgb.float() - want.rgb.float()).abs()
        assert diff.mean() < 4.0  # JPEG quality 95


def test_stride_and_max_frames(source, written, intr):
    ds = ReplicaDataset(str(written), width=W, height=H, frame_stride=2, max_frames=2, **intr)
    frames = ds.load_scene("office0").frames
    assert len(frames) == 2
    assert [f.name for f in frames] == ["frame000000", "frame000002"]
    assert [f.index for f in frames] == [0, 1]
    assert torch.equal(frames.poses(), source.frames.poses()[[0, 2]])
    assert torch.equal(frames[1].cam_to_world, source.frames[2].cam_to_world)


def test_mesh_inside_scene_folder_and_gt_dir(root, source, intr, tmp_path):
    (root / "office0_mesh.ply").rename(root / "office0" / "office0_mesh.ply")
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    (root / "ground_truth" / "office0.txt").rename(gt_dir / "office0.txt")
    ds = ReplicaDataset(str(root), width=W, height=H, gt_dir=str(gt_dir), **intr)
    scene = ds.load_scene("office0")
    assert torch.equal(scene.gt.instance_ids, source.gt.instance_ids)
    # without a GT file in the default place the scene simply has no GT
    assert ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0").gt is None


def test_no_protocol_scene(tmp_path):
    (tmp_path / "kitchen").mkdir()
    with pytest.raises(InputError, match="no Replica protocol scene") as err:
        ReplicaDataset(str(tmp_path))
    assert str(tmp_path) in str(err.value)
    with pytest.raises(InputError, match="does not exist"):
        ReplicaDataset(str(tmp_path), scenes=["room9"])


def test_wrong_image_size(root):
    with pytest.raises(InputError) as err:
        ReplicaDataset(str(root)).load_scene("office0")  # default 1200×680
    msg = str(err.value)
    assert "frame000000.jpg" in msg and f"{W}×{H}" in msg and "1200×680" in msg


def test_wrong_size_of_a_later_frame(root, intr):
    write_color(root / "office0" / "results" / "frame000003.jpg", np.zeros((H, W + 2, 3), np.uint8))
    frames = (
        ReplicaDataset(str(root), width=W, height=H, frame_stride=1, **intr)
        .load_scene("office0")
        .frames
    )
    with pytest.raises(InputError, match=r"frame000003\.jpg.*66×48"):
        frames[3]


def test_missing_depth_image_is_named(root, intr):
    (root / "office0" / "results" / "depth000005.png").unlink()
    with pytest.raises(
        InputError, match=r"no depth image for colour image frame000005\.jpg"
    ) as err:
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")
    assert str(root / "office0" / "results" / "depth000005.png") in str(err.value)


def test_unpaired_numbers(root, intr):
    res = root / "office0" / "results"
    (res / "depth000005.png").rename(res / "depth000009.png")
    with pytest.raises(InputError, match=r"depth000005\.png.*no depth image for colour image"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")


def test_traj_line_count(root, intr):
    traj = root / "office0" / "traj.txt"
    traj.write_text("".join(traj.read_text().splitlines(keepends=True)[:-1]))
    with pytest.raises(InputError, match=r"traj\.txt: trajectory has 5 poses but there are 6"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")


def test_traj_bad_line(root, intr):
    traj = root / "office0" / "traj.txt"
    lines = traj.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:15])
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"traj\.txt: line 3 must hold 16 numbers.*got 15"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")
    lines[2] = lines[3].replace(lines[3].split()[0], "abc", 1)
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"traj\.txt: line 3 holds a non-number"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")


def test_gt_length_mismatch(root, intr):
    gt = root / "ground_truth" / "office0.txt"
    gt.write_text("".join(gt.read_text().splitlines(keepends=True)[:-3]))
    with pytest.raises(InputError, match=r"office0\.txt: GT file has \d+ ids but the mesh has"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")


def test_missing_mesh(root, intr):
    (root / "office0_mesh.ply").unlink()
    with pytest.raises(InputError, match=r"office0_mesh\.ply"):
        ReplicaDataset(str(root), width=W, height=H, **intr).load_scene("office0")


def test_depth_not_16_bit(root, intr):
    from PIL import Image

    path = root / "office0" / "results" / "depth000001.png"
    Image.fromarray(np.zeros((H, W), np.uint8)).save(path)
    frames = (
        ReplicaDataset(str(root), width=W, height=H, frame_stride=1, **intr)
        .load_scene("office0")
        .frames
    )
    with pytest.raises(InputError, match=r"depth000001\.png: depth image must be a 16-bit"):
        frames[1]


def test_write_depth_overflow(tmp_path):
    with pytest.raises(InputError, match="does not fit 16 bits"):
        write_depth(tmp_path / "d.png", torch.full((2, 2), 20.0), 6553.5)
    assert not any(Path(tmp_path).iterdir())
