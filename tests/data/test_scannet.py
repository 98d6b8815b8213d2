"""ScanNet loader and writer: round trip from synthetic scenes, frames, GT mapping and errors."""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from PIL import Image

from ovmap.config import CONF_DIR, register_configs
from ovmap.data.labels import LABEL_MAP_NAME, read_label_map, write_label_map
from ovmap.data.plyio import read_ply, write_ply
from ovmap.data.scannet import ScanNetDataset
from ovmap.data.segs import write_segs_json
from ovmap.data.types import Frame, GroundTruth, ListFrameSource, Scene
from ovmap.errors import InputError
from ovmap.ops.superpoints import segment_mesh
from ovmap.synthetic import make_synthetic_scene
from ovmap.testing import write_scannet_scene

DEPTH_K = torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])


def _grid(x0: float, n: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """A flat n×n vertex grid at x offset x0: (n², 3) points and (2(n-1)², 3) faces."""
    ii, jj = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    pts = torch.stack([ii.flatten() * 0.1 + x0, jj.flatten() * 0.1, torch.zeros(n * n)], 1)
    idx = torch.arange(n * n).view(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([b, d, c], -1)]).view(-1, 3)
    return pts.float(), faces


def _small_scene(name: str = "scene0000_00", color_scale: int = 1, frames: int = 4) -> Scene:
    """Two flat patches (chair 2001, table 4002), `frames` 6×8 depth views."""
    pa, fa = _grid(0.0)
    pb, fb = _grid(2.0)
    points = torch.cat([pa, pb])
    faces = torch.cat([fa, fb + pa.shape[0]])
    gt = torch.cat([torch.full((25,), 2001), torch.full((25,), 4002)])
    rgb_K = None
    if color_scale != 1:
        rgb_K = DEPTH_K.clone()
        rgb_K[:2, :2] *= color_scale
        rgb_K[:2, 2] = (DEPTH_K[:2, 2] + 0.5) * color_scale - 0.5
    gen = torch.Generator().manual_seed(0)
    views = []
    for t in range(frames):
        pose = torch.eye(4)
        pose[:3, 3] = torch.tensor([0.1 * t, 0.0, -1.0])
        views.append(
            Frame(
                rgb=torch.randint(0, 255, (6 * color_scale, 8 * color_scale, 3), generator=gen).to(
                    torch.uint8
                ),
                depth=torch.full((6, 8), 1.5),
                K=DEPTH_K.clone(),
                cam_to_world=pose,
                index=t,
                rgb_K=rgb_K,
            )
        )
    colors = torch.randint(0, 255, (50, 3), generator=gen).to(torch.uint8)
    return Scene(name, points, colors, faces, ListFrameSource(views), GroundTruth(gt))


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    scene = make_synthetic_scene("tiny", seed=0, frames=6)
    root = tmp_path_factory.mktemp("scannet")
    write_scannet_scene(scene, root)
    return root, scene


@pytest.fixture
def small_root(tmp_path) -> Path:
    write_scannet_scene(_small_scene(), tmp_path)
    return tmp_path


def _scene_dir(root: Path, name: str = "scene0000_00") -> Path:
    return root / "scans" / name


def test_round_trip_synthetic(synthetic_root):
    root, src = synthetic_root
    scene = ScanNetDataset(str(root), frame_stride=1).load_scene(src.name)
    assert torch.equal(scene.points, src.points)
    assert torch.equal(scene.colors, src.colors)
    assert torch.equal(scene.faces, src.faces)
    assert torch.equal(scene.superpoints, segment_mesh(src.points, src.faces, 0.01, 20))
    agree = (scene.gt.instance_ids == src.gt.instance_ids).double().mean()
    assert agree >= 0.95
    assert scene.meta["root"] == str(_scene_dir(root, src.name))
    assert len(scene.frames) == len(src.frames)
    assert torch.equal(scene.frames.poses(), src.frames.poses())
    assert torch.equal(scene.frames.intrinsics(), src.frames.intrinsics())
    for t in (0, 3, len(src.frames) - 1):
        got, want = scene.frames[t], src.frames[t]
        assert got.name == str(t) and got.index == t
        assert torch.equal(got.K, want.K) and got.rgb_K is None
        assert torch.equal(got.cam_to_world, want.cam_to_world)
        assert (got.depth - want.depth).abs().max() <= 0.0005 + 1e-6
        assert torch.equal(got.depth == 0, want.depth == 0)
        assert (got.rgb.float() - want.rgb.float()).abs().mean() < 6  # jpg loss


def test_stride_and_max_frames(synthetic_root):
    root, src = synthetic_root
    frames = ScanNetDataset(str(root), frame_stride=2).load_scene(src.name).frames
    assert [frames[i].name for i in range(len(frames))] == ["0", "2", "4"]
    assert torch.equal(frames.poses(), src.frames.poses()[::2])
    assert torch.equal(frames[1].cam_to_world, src.frames[2].cam_to_world)
    capped = ScanNetDataset(str(root), frame_stride=2, max_frames=2).load_scene(src.name)
    assert len(capped.frames) == 2 and capped.frames[1].name == "2"


def test_written_stride_keeps_frame_ids(tmp_path):
    write_scannet_scene(_small_scene(frames=5), tmp_path, stride_written=2)
    frames = ScanNetDataset(str(tmp_path), frame_stride=1).load_scene("scene0000_00").frames
    assert [f.name for f in frames] == ["0", "2", "4"]


def test_small_scene_gt_exact(small_root):
    src = _small_scene()
    scene = ScanNetDataset(str(small_root)).load_scene("scene0000_00")
    assert torch.equal(scene.gt.instance_ids, src.gt.instance_ids)
    assert torch.equal(scene.frames[0].depth, src.frames[0].depth)


def test_color_and_depth_resolutions(tmp_path):
    src = _small_scene(color_scale=2)
    write_scannet_scene(src, tmp_path)
    frame = ScanNetDataset(str(tmp_path), frame_stride=1).load_scene(src.name).frames[0]
    assert frame.rgb.shape == (12, 16, 3) and frame.depth.shape == (6, 8)
    assert torch.equal(frame.K, DEPTH_K)
    assert torch.equal(frame.rgb_K, src.frames[0].rgb_K)
    assert torch.equal(frame.color_K, src.frames[0].rgb_K)


def test_inf_poses_skipped_with_one_warning(small_root, caplog):
    pose_dir = _scene_dir(small_root) / "pose"
    for t in (1, 2):
        (pose_dir / f"{t}.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4))
    with caplog.at_level(logging.WARNING):
        scene = ScanNetDataset(str(small_root), frame_stride=1).load_scene("scene0000_00")
    record = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(record) == 1 and "skipped 2 of 4 frames" in record[0].getMessage()
    assert str(pose_dir) in record[0].getMessage()
    assert [f.name for f in scene.frames] == ["0", "3"]
    assert scene.meta["skipped_frames"] == 2


def test_split_files_and_scene_listing(tmp_path):
    for name in ("scene0000_00", "scene0001_00"):
        write_scannet_scene(_small_scene(name, frames=1), tmp_path)
    (tmp_path / "scannetv2_val.txt").write_text("scene0001_00\n")
    assert ScanNetDataset(str(tmp_path), split="val").scene_names() == ["scene0001_00"]
    assert ScanNetDataset(str(tmp_path)).scene_names() == ["scene0000_00", "scene0001_00"]
    ds = ScanNetDataset(str(tmp_path), scenes=["scene0001_00"])
    assert [s.name for s in ds] == ["scene0001_00"]
    with pytest.raises(InputError, match=r"scannetv2_train\.txt"):
        ScanNetDataset(str(tmp_path), split="train")
    with pytest.raises(InputError, match="split must be one of"):
        ScanNetDataset(str(tmp_path), split="validation")
    with pytest.raises(InputError, match=r"scene0999_00.*scene0000_00, scene0001_00") as exc:
        ScanNetDataset(str(tmp_path), scenes=["scene0999_00"])
    assert str(tmp_path) in str(exc.value)


def test_scenes_win_over_split(tmp_path, caplog):
    for name in ("scene0000_00", "scene0001_00"):
        write_scannet_scene(_small_scene(name, frames=1), tmp_path)
    (tmp_path / "scannetv2_val.txt").write_text("scene0001_00\n")
    with caplog.at_level(logging.INFO, logger="ovmap.data.scannet"):
        ds = ScanNetDataset(str(tmp_path), scenes=["scene0000_00"], split="val")
    assert ds.scene_names() == ["scene0000_00"]
    ignored = [r for r in caplog.records if "split 'val' is ignored" in r.getMessage()]
    assert len(ignored) == 1 and ignored[0].levelno == logging.INFO
    # The split is not read: a root without split files takes scenes=[...] with the default split.
    (tmp_path / "scannetv2_val.txt").unlink()
    assert ScanNetDataset(str(tmp_path), scenes=["scene0001_00"], split="val").scene_names() == [
        "scene0001_00"
    ]


def test_scenes_override_wins_over_the_configs_default_split(small_root):
    # `ovmap dataset=scannet dataset.scenes=[...]`: conf/dataset/scannet.yaml sets split: val.
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            ["dataset=scannet", f"dataset.root={small_root}", "dataset.scenes=[scene0000_00]"],
        )
    assert cfg.dataset.split == "val"
    assert instantiate(cfg.dataset).scene_names() == ["scene0000_00"]


def test_label_mapping_drops_non_scannet200(small_root):
    write_label_map(small_root, {"chair": 2, "table": 9999})  # 9999: not a ScanNet200 id
    gt = ScanNetDataset(str(small_root)).load_scene("scene0000_00").gt.instance_ids
    assert gt[:25].eq(2001).all() and gt[25:].eq(0).all()
    write_label_map(small_root, {"table": 4})  # chair unknown to the table
    gt = ScanNetDataset(str(small_root)).load_scene("scene0000_00").gt.instance_ids
    assert gt[:25].eq(0).all() and gt[25:].eq(4002).all()


def test_missing_label_table(small_root):
    (small_root / LABEL_MAP_NAME).unlink()
    with pytest.raises(InputError, match=r"scannetv2-labels.combined.tsv.*ships with ScanNet"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")
    assert ScanNetDataset(str(small_root), load_gt=False).load_scene("scene0000_00").gt is None


def test_read_label_map_errors(tmp_path):
    path = tmp_path / "labels.tsv"
    path.write_text("id\tcategory\n1\twall\n")
    with pytest.raises(InputError, match=r"labels.tsv.*raw_category"):
        read_label_map(path)
    path.write_text("id\traw_category\nx\twall\n")
    with pytest.raises(InputError, match=r"labels.tsv: line 2"):
        read_label_map(path)


def test_frame_count_mismatch(small_root):
    (_scene_dir(small_root) / "depth" / "2.png").unlink()
    with pytest.raises(InputError, match=r"depth: color/ has 4 .jpg frames but depth/ has 3"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")


def test_missing_and_unreadable_images(small_root):
    folder = _scene_dir(small_root)
    frames = ScanNetDataset(str(small_root), frame_stride=1).load_scene("scene0000_00").frames
    (folder / "color" / "1.jpg").unlink()
    with pytest.raises(InputError, match=r"color/1.jpg: colour image does not exist"):
        frames[1]
    (folder / "color" / "2.jpg").write_bytes(b"not a jpeg")  # no header: an error at load
    with pytest.raises(InputError, match=r"color/2.jpg: cannot read colour image"):
        frames[2]
    (folder / "depth" / "3.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"depth/3.png: cannot read depth image"):
        frames[3]
    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(folder / "depth" / "0.png")
    with pytest.raises(InputError, match=r"depth/0.png: depth image must be a 16-bit"):
        frames[0]


@pytest.mark.parametrize(
    ("text", "message"),
    [("1 2 3\n", r"pose/0.txt: pose must be a 4×4 matrix; got 3"), ("a b\n", "only numbers")],
)
def test_bad_pose_file(small_root, text, message):
    (_scene_dir(small_root) / "pose" / "0.txt").write_text(text)
    with pytest.raises(InputError, match=message):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")


def test_segs_length_mismatch(small_root):
    folder = _scene_dir(small_root)
    path = folder / "scene0000_00_vh_clean_2.0.010000.segs.json"
    write_segs_json(path, torch.zeros(49, dtype=torch.int64), "scene0000_00", 0.01, 20)
    with pytest.raises(InputError, match=r"segs.json: 'segIndices' has 49 entries"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")


def test_bad_aggregation(small_root):
    path = _scene_dir(small_root) / "scene0000_00.aggregation.json"
    path.write_text(json.dumps({"segGroups": [{"label": "chair"}]}))
    with pytest.raises(InputError, match=r"aggregation.json: each segGroup needs"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")


def test_mesh_without_faces_is_noted(small_root, caplog):
    src = _small_scene()
    write_ply(_scene_dir(small_root) / "scene0000_00_vh_clean_2.ply", src.points, src.colors)
    with caplog.at_level(logging.WARNING, logger="ovmap.data.scannet"):
        scene = ScanNetDataset(str(small_root)).load_scene("scene0000_00")
    assert scene.faces is None and "no faces" in scene.meta["notes"][0]
    assert "no faces" in caplog.text
    assert scene.gt is not None


def test_bad_mesh_files(small_root):
    path = _scene_dir(small_root) / "scene0000_00_vh_clean_2.ply"
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(InputError, match=r"_vh_clean_2.ply: PLY file is truncated"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")
    path.unlink()
    with pytest.raises(InputError, match=r"_vh_clean_2.ply: mesh file not found"):
        ScanNetDataset(str(small_root)).load_scene("scene0000_00")


def test_read_ascii_ply(tmp_path):
    path = tmp_path / "m.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 0 1 2\n"
    )
    mesh = read_ply(path)
    assert mesh.points.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    assert mesh.colors[1].tolist() == [0, 255, 0] and mesh.faces.tolist() == [[0, 1, 2]]


def test_no_warning_on_clean_scene(small_root):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = ScanNetDataset(str(small_root)).load_scene("scene0000_00")
    assert len(scene.frames) == 1  # stride 10 of 4 frames


def test_bare_cloud_with_felzenszwalb_names_the_mesh_file(tmp_path):
    from ovmap.data.plyio import read_ply, write_ply
    from ovmap.data.scannet import ScanNetDataset
    from ovmap.stages.superpoints import SuperpointStage
    from ovmap.synthetic import make_synthetic_scene
    from ovmap.testing import write_scannet_scene

    scene = make_synthetic_scene("tiny", seed=0)
    folder = write_scannet_scene(scene, tmp_path)
    ply = folder / f"{scene.name}_vh_clean_2.ply"
    mesh = read_ply(ply)
    write_ply(ply, mesh.points, mesh.colors, None)  # the same vertices, no faces
    loaded = ScanNetDataset(str(tmp_path), scenes=[scene.name], load_gt=False).load_scene(
        scene.name
    )
    with pytest.raises(InputError, match=r"_vh_clean_2\.ply: scene .* needs a mesh with faces"):
        SuperpointStage("felzenszwalb")(loaded)


def test_colour_is_decoded_only_when_used(small_root):
    """Frames read the colour's header at load and decode it when ``rgb`` is first read; a
    JPEG cut short after its header is an error then, naming the file."""
    folder = _scene_dir(small_root)
    frames = ScanNetDataset(str(small_root), frame_stride=1).load_scene("scene0000_00").frames
    good = frames[0]
    assert good.color_is_lazy and good.color_size == tuple(good.rgb.shape[:2])
    assert not good.color_is_lazy and good.rgb.dtype == torch.uint8
    path = folder / "color" / "1.jpg"
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"\xff\xda") + 20])  # cut 20 bytes into the scan
    cut = frames[1]  # loading needs only the header
    assert cut.color_is_lazy and cut.color_size == good.color_size
    with pytest.raises(InputError, match=r"color/1.jpg: cannot decode colour image"):
        _ = cut.rgb
