"""RosbagDataset: a synthetic scene written as ROS 1 / ROS 2 bags (rosbags' own writers) and read
back; tf chains, pose topics, encodings, sync, the TSDF mesh, every error, and the main job."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.data.imageio import scale_intrinsics, write_mesh
from ovmap.data.ros_tf import PoseTrack, TfTree, quaternion_to_matrix, slerp
from ovmap.data.rosbag import RosbagDataset, RosbagFrameSource, RosbagOptions
from ovmap.data.types import ListFrameSource
from ovmap.errors import InputError
from ovmap.synthetic import SensorArtefacts, make_synthetic_scene
from ovmap.testing import upscale_color, write_rosbag

H, W = 48, 64
NFRAMES = 5
MM = 0.5e-3 + 1e-6  # 16-bit millimetre depth rounds to within half a millimetre


@pytest.fixture(scope="module")
def source():
    scene = make_synthetic_scene(
        "tiny", seed=0, artefacts=SensorArtefacts.none(), frames=NFRAMES, image_size=(H, W)
    )  # rendered once, not once per bag
    return dataclasses.replace(scene, frames=ListFrameSource(list(scene.frames)))


def _bag(tmp_path, version: int, name: str = "rec") -> str:
    return str(tmp_path / (f"{name}.bag" if version == 1 else name))


def _assert_frames(got: RosbagFrameSource, want, depth_tol=MM, colour_exact=True):
    assert len(got) == len(want)
    assert torch.allclose(got.poses(), want.poses(), atol=1e-5)
    for i in range(len(want)):
        g, w = got[i], want[i]
        assert g.name == f"{i:06d}" and g.index == i
        assert g.color_is_lazy  # colour is read from the bag only when used
        assert torch.equal(g.K, w.K)
        assert (g.rgb_K is None) == (w.rgb_K is None)
        assert torch.allclose(g.cam_to_world, w.cam_to_world, atol=1e-5)
        assert (g.depth - w.depth).abs().max() <= depth_tol
        if colour_exact:
            assert torch.equal(g.rgb, w.rgb)


# --- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("version", "storage", "poses"),
    [
        (1, "sqlite3", "tf"),
        (2, "sqlite3", "tf"),
        (2, "mcap", "tf"),
        (1, "sqlite3", "pose_stamped"),
        (2, "sqlite3", "pose_stamped"),
        (1, "sqlite3", "odometry"),
        (2, "mcap", "odometry"),
    ],
)
def test_round_trip(source, tmp_path, version, storage, poses):
    path = write_rosbag(source, _bag(tmp_path, version), version, storage=storage, poses=poses)
    pose_topic = None if poses == "tf" else "/camera/pose"
    frames = RosbagFrameSource(path, RosbagOptions(pose_topic=pose_topic))
    _assert_frames(frames, source.frames)
    # stamps: start + t · period, the depth images' header stamps
    assert torch.allclose(frames.stamps(), 1.7e9 + 0.1 * torch.arange(NFRAMES).double())


def test_index_is_built_on_first_use_only(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2)
    frames = RosbagFrameSource(path)
    assert frames._index is None
    assert len(frames) == NFRAMES and frames._index is not None
    frames.close()
    assert frames._index is None
    assert torch.equal(frames[-1].depth, RosbagFrameSource(path)[4].depth)  # reopened


@pytest.mark.parametrize(
    "encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "png", "bgr8+padding", "rgb8+padding"]
)
def test_colour_encodings(source, tmp_path, encoding):
    encoding, _, pad = encoding.partition("+")
    path = write_rosbag(
        source, _bag(tmp_path, 1), 1, color_encoding=encoding, row_padding=4 * bool(pad)
    )
    _assert_frames(RosbagFrameSource(path), source.frames)


def test_mono8_colour(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2, color_encoding="mono8")
    got = RosbagFrameSource(path)[1].rgb
    assert torch.equal(got, source.frames[1].rgb[:, :, :1].expand(H, W, 3))


def test_jpeg_colour(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2, storage="mcap", color_encoding="jpeg")
    frames = RosbagFrameSource(path)
    _assert_frames(frames, source.frames, colour_exact=False)
    err = (frames[2].rgb.float() - source.frames[2].rgb.float()).abs().mean()
    assert err < 8  # JPEG at quality 95 on a 64×48 render


@pytest.mark.parametrize(
    ("encoding", "tol"),
    [
        ("mono16", MM),
        ("32FC1", 0.0),
        ("16UC1; compressedDepth", MM),
        ("32FC1; compressedDepth", 2e-3),  # quantised inverse depth: ~d²/10100 m per step
    ],
)
def test_depth_encodings(source, tmp_path, encoding, tol):
    path = write_rosbag(source, _bag(tmp_path, 2), 2, depth_encoding=encoding)
    _assert_frames(RosbagFrameSource(path), source.frames, depth_tol=tol)


def test_depth_scale(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1), 1, depth_scale=5000.0)
    frames = RosbagFrameSource(path, RosbagOptions(depth_scale=5000.0))
    _assert_frames(frames, source.frames, depth_tol=0.1e-3 + 1e-6)


def test_body_frame_with_camera_axes_body(source, tmp_path):
    # camera_link is the camera's body frame (x forward, y left, z up): its pose turned into the
    # optical frame is the optical frame's pose from the full chain
    path = write_rosbag(source, _bag(tmp_path, 1), 1)
    opts = RosbagOptions(camera_frame="camera_link", camera_axes="body")
    _assert_frames(RosbagFrameSource(path, opts), source.frames)
    body = RosbagFrameSource(path, RosbagOptions(camera_frame="camera_link")).poses()
    assert not torch.allclose(body, source.frames.poses(), atol=1e-2)


def test_colour_of_another_size(source, tmp_path):
    big = upscale_color(source, 2)
    path = write_rosbag(big, _bag(tmp_path, 2), 2)
    depth_info = "/camera/aligned_depth_to_color/camera_info"
    frames = RosbagFrameSource(path, RosbagOptions(depth_camera_info_topic=depth_info))
    _assert_frames(frames, big.frames)
    assert torch.equal(frames[0].rgb_K, big.frames[0].rgb_K) and frames[0].rgb.shape == (96, 128, 3)
    # without the depth camera's info, depth K is the colour K scaled to depth's size
    scaled = RosbagFrameSource(path)[0]
    want = scale_intrinsics(big.frames[0].rgb_K, (2 * H, 2 * W), (H, W))
    assert torch.allclose(scaled.K, want) and torch.allclose(scaled.K, source.frames[0].K)


def test_sync_within_tolerance_and_dropped_frames(source, tmp_path, caplog):
    path = write_rosbag(source, _bag(tmp_path, 1), 1, color_delay=0.01, skip_color=(2,))
    with caplog.at_level(logging.WARNING, logger="ovmap.data.rosbag"):
        frames = RosbagFrameSource(path)
        assert [f.name for f in frames] == ["000000", "000001", "000003", "000004"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "1 of 5 depth images dropped: 1 without a colour image within 0.02 s" in warnings[0]
    assert torch.equal(frames[2].rgb, source.frames[3].rgb)
    assert frames.index.dropped == {"no colour": 1, "no pose": 0}


def test_stride_and_max_frames(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2)
    frames = RosbagFrameSource(path, RosbagOptions(frame_stride=2, max_frames=2))
    assert frames.names == ["000000", "000002"]
    assert torch.allclose(frames.poses(), source.frames.poses()[[0, 2]], atol=1e-5)


def test_record_time_sync(source, tmp_path):
    # colour header stamps 0.5 s off their record times: matched only by record time
    path = write_rosbag(source, _bag(tmp_path, 2), 2, color_header_shift=0.5)
    assert "nearest colour image is 0.1 s away" in _error(path)
    _assert_frames(RosbagFrameSource(path, RosbagOptions(use_header_stamps=False)), source.frames)


# --- the interpolation rule ----------------------------------------------------------------------


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_pose_track_interpolates_and_reports_gaps():
    track = PoseTrack()
    track.add(2_000_000_000, [2.0, 0, 0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90°
    track.add(1_000_000_000, [0.0, 0, 0], [0, 0, 0, 1.0])  # added out of order
    times = np.array([1_250_000_000, 1_000_000_000, 2_000_000_000, 500_000_000, 2_100_000_000])
    poses, gaps = track.at(times)
    # a quarter of the way: a quarter of the translation, a quarter of the angle (slerp)
    assert np.allclose(poses[0, :3, 3], [0.5, 0, 0]) and np.allclose(
        poses[0, :3, :3], _rz(np.pi / 8)
    )
    assert np.allclose(poses[1], np.eye(4)) and np.allclose(poses[2, :3, :3], _rz(np.pi / 2))
    # outside the samples: the end sample, at its distance
    assert np.allclose(poses[3], np.eye(4)) and np.allclose(poses[4, :3, 3], [2.0, 0, 0])
    assert np.allclose(gaps, [0.25, 0.0, 0.0, 0.5, 0.1])
    assert np.isinf(PoseTrack().at(times)[1]).all()


def test_slerp_matches_the_angle_along_one_axis():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    for a0, a1, w in [(0.1, 2.0, 0.3), (-1.0, 2.5, 0.9), (3.0, -3.0, 0.5)]:
        q = [np.r_[np.sin(a / 2) * axis, np.cos(a / 2)] for a in (a0, a1)]
        got = slerp(q[0][None], q[1][None], np.array([w]))[0]
        delta = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi  # the short way round
        a = a0 + w * delta
        want = np.r_[np.sin(a / 2) * axis, np.cos(a / 2)]
        assert np.allclose(quaternion_to_matrix(got), quaternion_to_matrix(want))


def test_tf_chain_matches_a_naive_product():
    rng = np.random.default_rng(0)

    def random_rigid():
        q = rng.normal(size=4)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quaternion_to_matrix(q), rng.normal(size=3)
        return T, q

    tree, edges = TfTree(), {}
    for parent, child in [("map", "odom"), ("odom", "base"), ("base", "cam"), ("map", "tag")]:
        T, q = random_rigid()
        edges[(parent, child)] = T
        tree.add("/" + parent, child, 0, T[:3, 3], q, static=True)
    poses, gaps = tree.lookup("tag", "cam", np.array([5, 6]))
    naive = np.linalg.inv(edges[("map", "tag")]) @ edges[("map", "odom")]
    naive = naive @ edges[("odom", "base")] @ edges[("base", "cam")]
    assert np.allclose(poses[0], naive) and np.allclose(poses[1], naive)
    assert (gaps == 0).all()
    assert tree.path("cam", "nowhere") is None and tree.path("cam", "cam") == []


# --- the dataset -----------------------------------------------------------------------------------


def test_dataset_with_a_cloud(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1, "kitchen"), 1)
    write_mesh(tmp_path / "kitchen.ply", source.points, source.colors, source.faces)
    ds = RosbagDataset(path, cloud=str(tmp_path / "kitchen.ply"))
    assert ds.scene_names() == ["kitchen"] and len(ds) == 1
    scene = ds.load_scene("kitchen")
    assert scene.meta["mesh_source"] == "mesh" and scene.meta["root"] == str(
        tmp_path / "kitchen_ovmap"
    )
    assert torch.equal(scene.points, source.points) and torch.equal(scene.faces, source.faces)
    _assert_frames(scene.frames, source.frames)
    with pytest.raises(InputError, match="unknown scene 'office'"):
        ds.load_scene("office")


def test_tsdf_mesh_built_and_cached(tmp_path, caplog):
    scene = make_synthetic_scene(
        "tiny", seed=0, artefacts=SensorArtefacts.none(), frames=8, image_size=(96, 128)
    )
    path = write_rosbag(scene, _bag(tmp_path, 2, "scan"), 2)
    caplog.set_level(logging.INFO, logger="ovmap.data.rosbag")
    fused = RosbagDataset(path).load_scene("scan")
    assert fused.meta["mesh_source"] == "tsdf" and "fusing 8 frames by TSDF" in caplog.text
    assert (tmp_path / "scan_ovmap" / "mesh_tsdf.ply").is_file()
    assert fused.faces is not None and fused.points.shape[0] > 200
    again = RosbagDataset(path).load_scene("scan")
    assert again.meta["mesh_source"] == "tsdf-cached"
    assert torch.equal(again.points, fused.points)
    other = RosbagDataset(path, max_frames=4, work_dir=str(tmp_path / "w")).load_scene("scan")
    assert other.meta["mesh_source"] == "tsdf" and other.meta["root"] == str(tmp_path / "w")
    assert RosbagDataset(path, max_frames=4).load_scene("scan").meta["mesh_source"] == "tsdf"


def test_config_composes_and_instantiates(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2, poses="odometry")
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            ["dataset=rosbag", f"dataset.path={path}", "dataset.pose_topic=/camera/pose"],
        )
    ds = instantiate(cfg.dataset)
    assert isinstance(ds, RosbagDataset) and ds.scene_names() == ["rec"]
    _assert_frames(ds.frame_source(), source.frames)


# --- errors ----------------------------------------------------------------------------------------


def _error(path, **options) -> str:
    with pytest.raises(InputError) as err:
        len(RosbagFrameSource(path, RosbagOptions(**options)))
    message = str(err.value)
    assert message.startswith(str(path)), message  # every error names the bag
    return message


def test_missing_and_unreadable_bags(tmp_path):
    with pytest.raises(InputError, match="bag does not exist"):
        RosbagDataset(str(tmp_path / "nowhere.bag"))
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    assert "cannot read the bag" in _error(tmp_path / "junk.bag")
    (tmp_path / "folder").mkdir()
    assert "ROS 2 bag folder with metadata.yaml" in _error(tmp_path / "folder")
    with pytest.raises(InputError, match="cloud"):
        RosbagDataset(str(tmp_path / "junk.bag"), cloud=str(tmp_path / "none.ply"))


def test_missing_topic_lists_the_bags_topics(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1), 1)
    message = _error(path, color_topic="/camera/rgb")
    assert "color_topic '/camera/rgb' is not in the bag" in message
    assert "/camera/color/image_raw (sensor_msgs/msg/Image, 5 messages)" in message
    assert "/tf (tf2_msgs/msg/TFMessage, 5 messages)" in message


def test_wrong_message_types(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 2), 2, poses="pose_stamped")
    message = _error(path, camera_info_topic="/camera/color/image_raw", pose_topic="/camera/pose")
    assert "camera_info_topic '/camera/color/image_raw' has messages of type " in message
    assert "sensor_msgs/msg/Image; expected sensor_msgs/msg/CameraInfo" in message
    message = _error(path, pose_topic="/camera/color/camera_info")
    assert (
        "pose_topic '/camera/color/camera_info' has messages of type sensor_msgs/msg/Camera"
        in message
    )
    assert "nav_msgs/msg/Odometry" in message
    assert "expected sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage" in _error(
        path, depth_topic="/camera/pose", pose_topic="/camera/pose"
    )


def test_no_camera_info(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1), 1, camera_info=False)
    assert "camera_info_topic '/camera/color/camera_info' is not in the bag" in _error(path)

    def declare_only(w):
        w.connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")

    path = write_rosbag(source, _bag(tmp_path, 2), 2, camera_info=False, extra=declare_only)
    assert "camera_info_topic '/camera/color/camera_info' has no messages" in _error(path)


def test_bad_intrinsics(source, tmp_path):
    K = source.frames[0].K.clone()
    K[0, 2], K[1, 2] = 2 * K[0, 2], 2 * K[1, 2]  # the K of a 128×96 camera
    path = write_rosbag(source, _bag(tmp_path, 1), 1, color_K=K)
    message = _error(path)
    assert "principal point" in message and "colour intrinsics (camera_info_topic" in message
    path = write_rosbag(source, _bag(tmp_path, 1, "zero"), 1, color_K=torch.zeros(3, 3))
    assert "focal lengths must be > 0" in _error(path)


def test_camera_info_of_another_size(source, tmp_path):
    path = write_rosbag(upscale_color(source, 2), _bag(tmp_path, 2), 2)
    message = _error(path, camera_info_topic="/camera/aligned_depth_to_color/camera_info")
    assert "CameraInfo is for 64×48 (W×H) images but the colour images are 128×96" in message


def test_no_tf_path(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1), 1)
    message = _error(path, camera_frame="camera_depth_optical_frame")
    assert "camera_frame 'camera_depth_optical_frame' is not a frame of /tf / /tf_static" in message
    assert (
        "frames seen: base_link, camera_color_optical_frame, camera_link, laser, map, odom"
        in message
    )

    def island(w):
        tf = w.msg("tf2_msgs/msg/TFMessage", transforms=[_transform(w, "world", "rig")])
        w.write("/tf_static", 1_700_000_000 * 10**9, tf)

    path = write_rosbag(source, _bag(tmp_path, 1, "island"), 1, extra=island)
    message = _error(path, world_frame="world")
    assert "no tf path between world_frame 'world' and camera_frame" in message
    assert "world → rig (static)" in message
    path = write_rosbag(source, _bag(tmp_path, 2), 2, poses="none")
    assert "poses come from tf (/tf, /tf_static) but the bag has neither" in _error(path)


def _transform(w, parent, child):
    vec = w.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    rot = w.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
    return w.msg(
        "geometry_msgs/msg/TransformStamped",
        header=w.header(0, parent),
        child_frame_id=child,
        transform=w.msg("geometry_msgs/msg/Transform", translation=vec, rotation=rot),
    )


def test_unsynchronised_streams(source, tmp_path):
    path = write_rosbag(source, _bag(tmp_path, 1), 1, color_delay=0.5)
    message = _error(path)
    assert "no depth image of /camera/aligned_depth_to_color/image_raw has both a colour" in message
    assert "the nearest colour image is 0.1 s away" in message
    path = write_rosbag(source, _bag(tmp_path, 2), 2, poses="pose_stamped", pose_delay=0.05)
    message = _error(path, pose_topic="/camera/pose")
    assert "the nearest pose sample 0.05 s" in message
    # with a looser pose tolerance the poses are interpolated between the delayed samples
    opts = RosbagOptions(pose_topic="/camera/pose", pose_tolerance=0.06)
    frames = RosbagFrameSource(path, opts)
    assert len(frames) == NFRAMES
    # frame 0 lies before the first sample: that sample's pose; the others sit half way
    assert torch.allclose(frames.poses()[0], source.frames.poses()[0], atol=1e-5)
    moved = (frames.poses()[1:, :3, 3] - source.frames.poses()[:-1, :3, 3]).norm(dim=1)
    step = (source.frames.poses()[1:, :3, 3] - source.frames.poses()[:-1, :3, 3]).norm(dim=1)
    assert torch.allclose(moved, step / 2, atol=0.02 * step.max())


def _image(w, encoding: str, channels: int):
    return w.msg(
        "sensor_msgs/msg/Image",
        header=w.header(1_700_000_000 * 10**9, "cam"),
        height=H,
        width=W,
        encoding=encoding,
        is_bigendian=0,
        step=W * channels,
        data=np.zeros(H * W * channels, np.uint8),
    )


def test_unsupported_encodings(source, tmp_path):
    def yuv(w):
        w.write("/camera/color/image_raw", 1_700_000_000 * 10**9, _image(w, "yuv422", 2))

    path = write_rosbag(source, _bag(tmp_path, 1), 1, color_topic="/other", extra=yuv)
    message = _error(path)
    assert "topic /camera/color/image_raw: colour encoding 'yuv422' is not supported" in message

    def depth8(w):
        w.write("/depth8", 1_700_000_000 * 10**9, _image(w, "8UC1", 1))

    path = write_rosbag(source, _bag(tmp_path, 2), 2, extra=depth8)
    assert "topic /depth8: depth encoding '8UC1' is not supported" in _error(
        path, depth_topic="/depth8"
    )
    # compressed colour on the depth topic: a JPEG is not depth
    path = write_rosbag(source, _bag(tmp_path, 2, "jpg"), 2, color_encoding="jpeg")
    assert "is not supported" in _error(path, depth_topic="/camera/color/image_raw")


def test_bad_options():
    with pytest.raises(InputError, match=r"dataset.camera_axes must be one of optical, body"):
        RosbagOptions(camera_axes="ned")
    with pytest.raises(
        InputError, match=r"dataset.sync_tolerance must be a finite number > 0 seconds"
    ):
        RosbagOptions(sync_tolerance=0)
    with pytest.raises(InputError, match="frame_stride"):
        RosbagOptions(frame_stride=0)


# --- the main job ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_main_job_runs_on_a_bag(tmp_path):
    from ovmap.map import InstanceMap
    from ovmap.run import run
    from ovmap.segment2d import write_masks2d
    from ovmap.synthetic import SimulatedSegmenter

    scene = make_synthetic_scene("tiny", seed=0, frames=10, image_size=(120, 160))
    path = write_rosbag(scene, tmp_path / "office.bag", 1)
    write_mesh(tmp_path / "office.ply", scene.points, scene.colors, scene.faces)
    segmenter = SimulatedSegmenter(noise=0.0)
    for i in range(len(scene.frames)):  # masks made "elsewhere", beside the bag
        write_masks2d(tmp_path / "office_ovmap" / "masks2d", f"{i:06d}", segmenter(scene.frames[i]))
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            [
                "dataset=rosbag",
                f"dataset.path={path}",
                f"dataset.cloud={tmp_path / 'office.ply'}",
                "segmenter=precomputed",
                "pictures=false",
            ],
        )
    ap = run(cfg, tmp_path / "run")
    assert np.isnan(ap)  # a bag has no ground truth: maps written, nothing scored
    imap = InstanceMap.load(tmp_path / "run" / "maps" / "office.npz")
    assert imap.num_instances >= 5 and imap.config["dataset"]["path"] == str(path)


@pytest.mark.slow
def test_cli_names_a_missing_bag(tmp_path, scripts):
    proc = scripts.run(
        "ovmap",
        "dataset=rosbag",
        f"dataset.path={tmp_path}/gone.bag",
        f"hydra.run.dir={tmp_path}",
        ok=False,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert f"{tmp_path}/gone.bag: bag does not exist" in proc.stderr
