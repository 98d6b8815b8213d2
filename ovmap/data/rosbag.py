"""`RosbagDataset` (``dataset=rosbag``): posed RGB-D frames from a ROS 1 ``.bag`` or a ROS 2 bag
(a folder with ``metadata.yaml`` and ``.db3`` or ``.mcap`` files), read with the pure-Python
``rosbags`` package (no ROS install). See ``docs/rosbag.md``.

A frame is one depth image, its nearest colour image and the camera pose at the depth image's
time:

- **Time** of a message: its ``header.stamp`` (``use_header_stamps``; a zero stamp falls back to
  the bag's record time), else the record time.
- **Sync**: each depth image takes the colour image nearest in time and the pose at its time; it
  is kept when the colour image is within ``sync_tolerance`` seconds and the pose's nearest
  sample within ``pose_tolerance`` (default: ``sync_tolerance``). Poses follow the
  interpolation rule of ``ovmap.data.ros_tf``: linear / slerp between the samples around the
  time, the end sample just outside them; through a tf chain the gap is the worst timed edge's.
  Depth images without both are dropped with one warning giving the counts; none kept is an
  error giving the nearest gaps found. ``frame_stride`` / ``max_frames`` apply after sync.
- **Poses** are camera-to-world in OpenCV camera axes (x right, y down, z forward), i.e. the pose
  of a ROS *optical* frame: from ``/tf`` + ``/tf_static`` as ``world_frame → … → camera_frame``
  (the chain composed through every frame between, each timed edge interpolated), or from
  ``pose_topic`` (``PoseStamped``, ``PoseWithCovarianceStamped``, ``Odometry``,
  ``TransformStamped``: the pose of the camera in the world). ``camera_axes="body"`` takes the
  named frame / topic pose as a ROS body frame (x forward, y left, z up) and turns it into the
  optical frame (``ros_tf.BODY_TO_OPTICAL``).
- **Intrinsics**: K of the colour image from the first ``CameraInfo`` on ``camera_info_topic``
  (``k``; ``p``'s left 3×3 with ``use_projection_matrix``), checked against the colour images'
  size. The depth K comes from ``depth_camera_info_topic`` when given; else it is the colour K
  when depth has the colour size (depth registered to colour, e.g. RealSense's
  ``aligned_depth_to_color``), or the colour K scaled to the depth size (same field of view
  assumed, logged). Distortion is not undone (a warning when the coefficients are not zero).

``RosbagFrameSource`` indexes the bag on first use (one pass that keeps only times, message
locations and the poses) and reads each frame's messages from the bag when the frame is loaded;
colour is a ``LazyImage`` read and decoded only when used. ``ovmap.testing.write_rosbag``
writes a scene as a bag.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from torch import Tensor

from ovmap.data.base import Dataset
from ovmap.data.checks import check_frame_size, check_intrinsics
from ovmap.data.imageio import MeshData, read_mesh, scale_intrinsics
from ovmap.data.ros_images import (
    IMAGE_TYPES,
    check_color_encoding,
    check_depth_encoding,
    decode_color,
    decode_depth,
    image_size,
)
from ovmap.data.ros_tf import BODY_TO_OPTICAL, PoseTrack, TfTree
from ovmap.data.tsdf_cache import cached_tsdf_mesh
from ovmap.data.types import Frame, FrameSource, LazyImage, Scene, SceneStream
from ovmap.errors import InputError
from ovmap.utils.extras import require
from ovmap.utils.params import AtLeastOne, DepthScale, Metres, Range, check_fields, checked, choices

log = logging.getLogger(__name__)

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/TransformStamped",
)
CameraAxes = Literal["optical", "body"]
CAMERA_AXES = choices(CameraAxes)

Seconds = Annotated[float, Range(gt=0, finite=True, what="seconds")]


@dataclass(frozen=True)
class RosbagOptions:
    """Which topics and frames of a bag make the frames, and how they are matched.

    Attributes:
        color_topic: ``sensor_msgs/Image`` or ``CompressedImage`` colour.
        depth_topic: ``sensor_msgs/Image`` or ``CompressedImage`` depth, registered to colour.
        camera_info_topic: the colour camera's ``sensor_msgs/CameraInfo``.
        depth_camera_info_topic: the depth camera's, or None (see the module docstring).
        pose_topic: a pose topic (``PoseStamped``, ``PoseWithCovarianceStamped``, ``Odometry``,
            ``TransformStamped``) giving the camera's pose; None = poses from tf.
        world_frame, camera_frame: the tf frames whose chain is the camera-to-world pose
            (``camera_frame`` is the optical frame unless ``camera_axes="body"``).
        camera_axes: ``"optical"`` (x right, y down, z forward) or ``"body"`` (x forward,
            y left, z up) for the frame ``camera_frame`` / ``pose_topic`` names.
        tf_topic, tf_static_topic: where tf is recorded.
        sync_tolerance: largest time (s) between a depth image and its colour image.
        pose_tolerance: largest time (s) between a depth image and the nearest pose sample
            (tf edge or pose topic); None = ``sync_tolerance``. Raise it for slow odometry:
            poses between two samples are interpolated.
        use_header_stamps: match by ``header.stamp``; False = by the bag's record time.
        use_projection_matrix: K from ``CameraInfo.p`` (rectified images) instead of ``k``.
        depth_scale: 16-bit depth value per metre (1000 = millimetres); 32FC1 is metres.
        frame_stride: keep every n-th matched frame; max_frames: at most this many after it.
    """

    color_topic: str = "/camera/color/image_raw"
    depth_topic: str = "/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str = "/camera/color/camera_info"
    depth_camera_info_topic: str | None = None
    pose_topic: str | None = None
    world_frame: str = "map"
    camera_frame: str = "camera_color_optical_frame"
    camera_axes: CameraAxes = "optical"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    sync_tolerance: Seconds = 0.02
    pose_tolerance: Seconds | None = None
    use_header_stamps: bool = True
    use_projection_matrix: bool = False
    depth_scale: DepthScale = 1000.0
    frame_stride: AtLeastOne = 1
    max_frames: AtLeastOne | None = None

    @property
    def pose_gap(self) -> float:
        """The pose tolerance in force (s)."""
        return self.sync_tolerance if self.pose_tolerance is None else float(self.pose_tolerance)

    def __post_init__(self) -> None:
        for key in ("color_topic", "depth_topic", "camera_info_topic", "tf_topic"):
            if not str(getattr(self, key)).strip():
                raise InputError(f"{key} must name a topic; got {getattr(self, key)!r}")
        if self.pose_topic is None and not (self.world_frame and self.camera_frame):
            raise InputError(
                "poses from tf need world_frame and camera_frame (or set pose_topic); got "
                f"{self.world_frame!r}, {self.camera_frame!r}"
            )
        check_fields(self, "dataset")


def _stamp_ns(msg) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _field(msg, name: str):
    """A ``CameraInfo`` matrix field: ROS 2 names it ``k``, ROS 1 ``K``."""
    value = getattr(msg, name, None)
    return getattr(msg, name.upper()) if value is None else value


class _Bag:
    """One open bag; reads are serialised by a lock (the readers keep a file position)."""

    def __init__(self, path: Path):
        AnyReader = require("rosbags.highlevel", "dataset=rosbag").AnyReader
        typesys = require("rosbags.typesys", "dataset=rosbag")
        Stores, get_typestore = typesys.Stores, typesys.get_typestore

        self.path = path
        if not path.exists():
            raise InputError("bag does not exist", path=path)
        try:
            # bags without embedded definitions (ROS 2 before Iron) use Humble's standard types
            reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as error:  # rosbags' errors are many types; none may reach a user
            raise InputError(
                f"cannot read the bag ({type(error).__name__}: {error}); expected a ROS 1 .bag "
                "file or a ROS 2 bag folder with metadata.yaml and .db3 or .mcap files",
                path=path,
            ) from None
        self.reader = reader
        self.lock = threading.Lock()
        self.connections = {c.id: c for c in reader.connections}
        self._finalizer = weakref.finalize(self, _close_quietly, reader)

    def close(self) -> None:
        self._finalizer()

    def topics(self) -> dict[str, tuple[str | None, int]]:
        """Topic → (message type, message count)."""
        return {name: (t.msgtype, t.msgcount) for name, t in self.reader.topics.items()}

    def listing(self) -> str:
        """The bag's topics and types, for messages."""
        topics = self.topics()
        if not topics:
            return "the bag has no topics"
        rows = [f"{name} ({typ}, {n} messages)" for name, (typ, n) in sorted(topics.items())]
        return "the bag has: " + "; ".join(rows)

    def deserialize(self, raw: bytes, conn, topic: str):
        try:
            return self.reader.deserialize(raw, conn.msgtype)
        except Exception as error:
            raise InputError(
                f"topic {topic}: cannot decode a {conn.msgtype} message ({error})", path=self.path
            ) from None

    def messages(self, conns):
        """(connection, record time ns, raw bytes) of the connections, in record order."""
        try:
            yield from self.reader.messages(connections=conns)
        except InputError:
            raise
        except Exception as error:
            raise InputError(
                f"cannot read the bag's messages ({type(error).__name__}: {error})", path=self.path
            ) from None

    def fetch(self, conn_id: int, bag_ns: int, nth: int, topic: str):
        """The ``nth`` message of a connection recorded at ``bag_ns``, deserialised."""
        conn = self.connections[conn_id]
        with self.lock:
            found = None
            for k, (_, _, raw) in enumerate(
                self.reader.messages(connections=[conn], start=bag_ns, stop=bag_ns + 1)
            ):
                if k == nth:
                    found = raw
                    break
        if found is None:
            raise InputError(
                f"topic {topic}: the message recorded at {bag_ns} ns is gone (was the bag "
                "changed after it was indexed?)",
                path=self.path,
            )
        return self.deserialize(found, conn, topic)


def _close_quietly(reader) -> None:
    try:
        reader.close()
    except Exception:  # already closed, or the interpreter is shutting down
        pass


@dataclass
class _Refs:
    """Where a topic's messages are, one row per message in record order.

    Attributes:
        stamps: (M,) int64 sync time, ns. bag_ns: (M,) int64 record time, ns.
        nth: (M,) int64 position among its connection's messages of that record time.
        conn: (M,) int64 connection id.
    """

    stamps: np.ndarray
    bag_ns: np.ndarray
    nth: np.ndarray
    conn: np.ndarray

    @classmethod
    def build(cls, rows: list[tuple[int, int, int, int]]) -> _Refs:
        a = np.asarray(rows, dtype=np.int64).reshape(-1, 4)
        return cls(a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy(), a[:, 3].copy())


@dataclass
class RosbagIndex:
    """What indexing a bag found: the kept frames' message locations, poses and cameras.

    Attributes:
        names: ``Frame.name`` of each kept frame: the depth message's position on its topic
            (record order), zero-padded (``"000012"``).
        stamps: (T,) int64 sync time of each frame's depth image, ns.
        depth, color: rows (conn id, record ns, nth) locating each frame's depth / colour message.
        poses: (T, 4, 4) float32 camera-to-world, OpenCV axes.
        K: (3, 3) float32 depth intrinsics; rgb_K: colour intrinsics, or None (same as ``K``).
        depth_size, color_size: (H, W) of the first depth / colour message.
        depth_type, color_type: the topics' message types.
        num_depth: depth messages in the bag; dropped: how many had no colour / no pose.
    """

    names: list[str]
    stamps: np.ndarray
    depth: np.ndarray
    color: np.ndarray
    poses: Tensor
    K: Tensor
    rgb_K: Tensor | None
    depth_size: tuple[int, int]
    color_size: tuple[int, int]
    depth_type: str
    color_type: str
    num_depth: int
    dropped: dict[str, int]


def _nearest(sorted_stamps: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of ``sorted_stamps`` (S,) to each of ``times`` (T,), and the gap (s)."""
    if sorted_stamps.size == 0:
        return np.zeros(times.shape, np.int64), np.full(times.shape, np.inf)
    i = np.searchsorted(sorted_stamps, times)
    lo = np.clip(i - 1, 0, sorted_stamps.size - 1)
    hi = np.clip(i, 0, sorted_stamps.size - 1)
    d_lo, d_hi = np.abs(times - sorted_stamps[lo]), np.abs(sorted_stamps[hi] - times)
    pick = np.where(d_hi < d_lo, hi, lo)
    return pick, np.minimum(d_lo, d_hi) * 1e-9


@dataclass
class _Scan:
    """What the pass over a bag collects.

    Attributes:
        rows: depth / colour topic → (sync ns, record ns, nth, conn id) per message.
        first: depth / colour topic → its first message (sizes).
        infos: CameraInfo topic → its first message.
        tree: the tf transforms (poses from tf); track: the pose topic's samples.
    """

    rows: dict[str, list[tuple[int, int, int, int]]]
    first: dict[str, object]
    infos: dict[str, object]
    tree: TfTree
    track: PoseTrack


class _Indexer:
    """The one pass over a bag that builds its ``RosbagIndex``."""

    def __init__(self, bag: _Bag, opts: RosbagOptions):
        self.bag, self.opts, self.path = bag, opts, bag.path

    def _fail(self, message: str) -> InputError:
        return InputError(message, path=self.path)

    def _check_topic(self, key: str, topic: str, types: tuple[str, ...]) -> str:
        have = self.bag.topics().get(topic)
        if have is None:
            raise self._fail(f"{key} {topic!r} is not in the bag; {self.bag.listing()}")
        if have[0] not in types:
            raise self._fail(
                f"{key} {topic!r} has messages of type {have[0]}; expected {' or '.join(types)}"
            )
        return str(have[0])

    def _time(self, msg, bag_ns: int) -> int:
        if self.opts.use_header_stamps:
            stamp = _stamp_ns(msg)
            if stamp != 0:
                return stamp
        return bag_ns

    def _vector(self, v, names: str, topic: str, bag_ns: int) -> list[float]:
        out = [float(getattr(v, n)) for n in names]
        if not all(math.isfinite(x) for x in out):
            raise self._fail(f"topic {topic}: a pose at record time {bag_ns} ns is not finite")
        if len(out) == 4 and math.sqrt(sum(x * x for x in out)) < 1e-9:
            raise self._fail(f"topic {topic}: a zero quaternion at record time {bag_ns} ns")
        return out

    def run(self) -> RosbagIndex:
        """Checks the topics, scans the bag once, then matches the streams."""
        depth_type, color_type, pose_type = self._check_topics()
        scan = self._scan()
        o = self.opts
        for key, topic in (("depth_topic", o.depth_topic), ("color_topic", o.color_topic)):
            if not scan.rows[topic]:
                raise self._fail(f"{key} {topic!r} has no messages")
        depth = _Refs.build(scan.rows[o.depth_topic])
        color = _Refs.build(scan.rows[o.color_topic])
        depth_first, color_first = scan.first[o.depth_topic], scan.first[o.color_topic]
        depth_size = image_size(depth_first, depth_type, self.path, o.depth_topic, True)
        color_size = image_size(color_first, color_type, self.path, o.color_topic, False)
        K, rgb_K = self._intrinsics(scan.infos, depth_size, color_size)

        # every depth image in time order; each takes its nearest colour image and its pose
        order = np.argsort(depth.stamps, kind="stable")
        times = depth.stamps[order]
        color_order = np.argsort(color.stamps, kind="stable")
        pick, color_gap = _nearest(color.stamps[color_order], times)
        poses, pose_gap = self._poses(scan.tree, scan.track, pose_type, times)
        ok, dropped = self._match(color_gap, pose_gap)
        kept = np.flatnonzero(ok)[:: int(o.frame_stride)][: o.max_frames]
        d, c = order[kept], color_order[pick[kept]]
        return RosbagIndex(
            names=[f"{int(i):06d}" for i in d],
            stamps=times[kept].copy(),
            depth=np.stack([depth.conn[d], depth.bag_ns[d], depth.nth[d]], axis=1),
            color=np.stack([color.conn[c], color.bag_ns[c], color.nth[c]], axis=1),
            poses=torch.from_numpy(poses[kept].astype(np.float32)),
            K=K,
            rgb_K=rgb_K,
            depth_size=depth_size,
            color_size=color_size,
            depth_type=depth_type,
            color_type=color_type,
            num_depth=int(ok.size),
            dropped=dropped,
        )

    def _check_topics(self) -> tuple[str, str, str | None]:
        """(depth, colour, pose topic) message types, after checking every topic in play."""
        o, bag = self.opts, self.bag
        depth_type = self._check_topic("depth_topic", o.depth_topic, IMAGE_TYPES)
        color_type = self._check_topic("color_topic", o.color_topic, IMAGE_TYPES)
        self._check_topic("camera_info_topic", o.camera_info_topic, (CAMERA_INFO,))
        if o.depth_camera_info_topic:
            self._check_topic("depth_camera_info_topic", o.depth_camera_info_topic, (CAMERA_INFO,))
        if o.pose_topic:
            return depth_type, color_type, self._check_topic("pose_topic", o.pose_topic, POSE_TYPES)
        have = bag.topics()
        tf_topics = [t for t in (o.tf_topic, o.tf_static_topic) if t in have]
        if not tf_topics:
            raise self._fail(
                f"poses come from tf ({o.tf_topic}, {o.tf_static_topic}) but the bag has "
                f"neither; set pose_topic to a pose topic instead; {bag.listing()}"
            )
        for t in tf_topics:
            self._check_topic("tf topic", t, TF_TYPES)
        return depth_type, color_type, None

    def _scan(self) -> _Scan:
        """The one pass over the topics in play, in record order."""
        o, bag = self.opts, self.bag
        wanted = {o.depth_topic, o.color_topic, o.camera_info_topic}
        wanted |= {t for t in (o.depth_camera_info_topic, o.pose_topic) if t}
        if not o.pose_topic:
            wanted |= {o.tf_topic, o.tf_static_topic}
        conns = [c for c in bag.connections.values() if c.topic in wanted]
        scan = _Scan({o.depth_topic: [], o.color_topic: []}, {}, {}, TfTree(), PoseTrack())
        last: dict[int, tuple[int, int]] = {}  # conn id → (record ns, messages at it so far)
        for conn, bag_ns, raw in bag.messages(conns):
            topic = conn.topic
            if topic in scan.infos:
                continue  # the first CameraInfo is the one used
            msg = bag.deserialize(raw, conn, topic)
            if topic in scan.rows:
                prev, count = last.get(conn.id, (None, 0))
                nth = count if prev == bag_ns else 0
                last[conn.id] = (bag_ns, nth + 1)
                if topic == o.depth_topic:
                    check_depth_encoding(msg, conn.msgtype, self.path, topic)
                if topic == o.color_topic:
                    check_color_encoding(msg, conn.msgtype, self.path, topic)
                scan.first.setdefault(topic, msg)
                scan.rows[topic].append((self._time(msg, bag_ns), bag_ns, nth, conn.id))
            if topic in (o.camera_info_topic, o.depth_camera_info_topic):
                scan.infos[topic] = msg
            elif topic == o.pose_topic:
                if hasattr(msg, "transform"):  # TransformStamped
                    t, q = msg.transform.translation, msg.transform.rotation
                else:  # PoseStamped: pose; Odometry, PoseWithCovarianceStamped: pose.pose
                    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                    t, q = pose.position, pose.orientation
                scan.track.add(
                    self._time(msg, bag_ns),
                    self._vector(t, "xyz", topic, bag_ns),
                    self._vector(q, "xyzw", topic, bag_ns),
                )
            elif not o.pose_topic and topic in (o.tf_topic, o.tf_static_topic):
                for tf in msg.transforms:
                    tr = tf.transform
                    scan.tree.add(
                        tf.header.frame_id,
                        tf.child_frame_id,
                        self._time(tf, bag_ns),
                        self._vector(tr.translation, "xyz", topic, bag_ns),
                        self._vector(tr.rotation, "xyzw", topic, bag_ns),
                        static=topic == o.tf_static_topic,
                    )
        return scan

    def _match(self, color_gap: np.ndarray, pose_gap: np.ndarray) -> tuple[np.ndarray, dict]:
        """Which depth images keep (T,) bool, and the dropped counts (one warning)."""
        o = self.opts
        tol, ptol = o.sync_tolerance, o.pose_gap
        ok = (color_gap <= tol) & (pose_gap <= ptol)
        if not ok.any():
            paired = _seconds(_min(pose_gap, color_gap <= tol))
            raise self._fail(
                f"no depth image of {o.depth_topic} has both a colour image ({o.color_topic}) "
                f"within sync_tolerance {tol:g} s and a pose sample ({self._pose_source()}) "
                f"within {ptol:g} s: the nearest colour image is {_seconds(color_gap.min())} "
                f"away, the nearest pose sample {_seconds(pose_gap.min())}; among depth images "
                f"with a colour match the nearest pose is {paired}; raise sync_tolerance / "
                "pose_tolerance or check the stamps (use_header_stamps=false matches by record "
                "time)"
            )
        dropped = {
            "no colour": int((color_gap > tol).sum()),
            "no pose": int(((color_gap <= tol) & (pose_gap > ptol)).sum()),
        }
        if not ok.all():
            log.warning(
                "%s: %d of %d depth images dropped: %d without a colour image within %g s, "
                "%d without a pose sample within %g s (%s)",
                self.path,
                int((~ok).sum()),
                ok.size,
                dropped["no colour"],
                tol,
                dropped["no pose"],
                ptol,
                self._pose_source(),
            )
        return ok, dropped

    def _pose_source(self) -> str:
        o = self.opts
        if o.pose_topic:
            return f"pose_topic {o.pose_topic}"
        return f"tf {o.world_frame} → {o.camera_frame}"

    def _poses(self, tree: TfTree, track: PoseTrack, pose_type, times) -> tuple:
        o = self.opts
        if o.pose_topic:
            if not len(track):
                raise self._fail(f"pose_topic {o.pose_topic!r} ({pose_type}) has no messages")
            poses, gaps = track.at(times)
        else:
            frames = tree.frames()
            for key, frame in (("world_frame", o.world_frame), ("camera_frame", o.camera_frame)):
                if TfTree.clean(frame) not in frames:
                    raise self._fail(
                        f"{key} {frame!r} is not a frame of {o.tf_topic} / {o.tf_static_topic}; "
                        + tree.describe()
                    )
            if tree.path(o.world_frame, o.camera_frame) is None:
                raise self._fail(
                    f"no tf path between world_frame {o.world_frame!r} and camera_frame "
                    f"{o.camera_frame!r} (they are in separate trees); " + tree.describe()
                )
            poses, gaps = tree.lookup(o.world_frame, o.camera_frame, times)
        if o.camera_axes == "body":
            poses = poses @ BODY_TO_OPTICAL
        return poses, gaps

    def _camera_info(self, infos: dict, key: str, topic: str, size, what: str) -> Tensor:
        o = self.opts
        msg = infos.get(topic)
        if msg is None:
            raise self._fail(f"{key} {topic!r} has no messages: the {what} intrinsics come from it")
        if o.use_projection_matrix:
            K = np.asarray(_field(msg, "p"), dtype=np.float64).reshape(3, 4)[:, :3]
        else:
            K = np.asarray(_field(msg, "k"), dtype=np.float64).reshape(3, 3)
        h, w = int(msg.height), int(msg.width)
        if (h, w) != (0, 0) and (h, w) != tuple(size):
            raise self._fail(
                f"{key} {topic!r}: CameraInfo is for {w}×{h} (W×H) images but the {what} "
                f"images are {size[1]}×{size[0]}"
            )
        dist = np.asarray(_field(msg, "d"), dtype=np.float64)
        if dist.size and np.abs(dist).max() > 0 and not o.use_projection_matrix:
            log.warning(
                "%s: %s %s has distortion %s (%s); images are used as they are: record the "
                "rectified topic (image_rect*) if this matters",
                self.path,
                key,
                topic,
                msg.distortion_model,
                " ".join(f"{v:.3g}" for v in dist),
            )
        check_intrinsics(K, size, self.path, f"{what} intrinsics ({key} {topic})")
        return torch.from_numpy(K.astype(np.float32))

    def _intrinsics(self, infos: dict, depth_size, color_size) -> tuple[Tensor, Tensor | None]:
        o = self.opts
        color_K = self._camera_info(
            infos, "camera_info_topic", o.camera_info_topic, color_size, "colour"
        )
        if o.depth_camera_info_topic:
            K = self._camera_info(
                infos, "depth_camera_info_topic", o.depth_camera_info_topic, depth_size, "depth"
            )
        elif depth_size == color_size:
            K = color_K
        else:
            K = scale_intrinsics(color_K, color_size, depth_size)
            log.info(
                "%s: depth is %d×%d, colour %d×%d and no depth_camera_info_topic: the depth K is "
                "the colour K scaled (same field of view assumed)",
                self.path,
                depth_size[1],
                depth_size[0],
                color_size[1],
                color_size[0],
            )
            check_intrinsics(K, depth_size, self.path, "depth intrinsics (scaled colour K)")
        rgb_K = None if depth_size == color_size and torch.equal(K, color_K) else color_K
        return K, rgb_K


def _min(values: np.ndarray, where: np.ndarray) -> float:
    return float(values[where].min()) if where.any() else math.inf


def _seconds(x: float) -> str:
    return "never (no samples)" if not math.isfinite(x) else f"{x:.3g} s"


class RosbagFrameSource(FrameSource):
    """Frames of one bag, in time order, read from the bag one at a time.

    The bag is opened and indexed on first use (``index``): one pass reading every message of
    the topics in play, keeping only times, message locations, poses and intrinsics. ``load``
    then reads the frame's depth message (and, when the colour is first used, its colour
    message) back from the bag.

    Args:
        path: a ROS 1 ``.bag`` file or a ROS 2 bag folder (or one of its ``.db3`` / ``.mcap``).
        options: topics, frames and sync rules; None = the defaults.
    """

    threadsafe_load = True  # bag reads under a lock, then decoding

    def __init__(self, path: str | Path, options: RosbagOptions | None = None):
        self.path = Path(path)
        self.options = options or RosbagOptions()
        self._bag: _Bag | None = None
        self._index: RosbagIndex | None = None
        self._lock = threading.Lock()

    @property
    def index(self) -> RosbagIndex:
        """The bag's index, built on first use."""
        with self._lock:
            if self._index is None:
                self._bag = _Bag(self.path)
                try:
                    self._index = _Indexer(self._bag, self.options).run()
                except BaseException:
                    self._bag.close()
                    self._bag = None
                    raise
            return self._index

    def close(self) -> None:
        """Closes the bag (a later read opens and indexes it again)."""
        with self._lock:
            if self._bag is not None:
                self._bag.close()
            self._bag, self._index = None, None

    def __len__(self) -> int:
        return len(self.index.names)

    @property
    def names(self) -> list[str]:
        return self.index.names

    def stamps(self) -> Tensor:
        """(T,) float64 time of each frame's depth image, seconds."""
        return torch.from_numpy(self.index.stamps.astype(np.float64) * 1e-9)

    def _read(self, row: np.ndarray, topic: str):
        assert self._bag is not None
        return self._bag.fetch(int(row[0]), int(row[1]), int(row[2]), topic)

    def _colour(self, i: int) -> Tensor:
        o, idx = self.options, self.index
        msg = self._read(idx.color[i], o.color_topic)
        return torch.from_numpy(decode_color(msg, idx.color_type, self.path, o.color_topic))

    def load(self, i: int) -> Frame:
        o, idx = self.options, self.index
        msg = self._read(idx.depth[i], o.depth_topic)
        depth = decode_depth(msg, idx.depth_type, o.depth_scale, self.path, o.depth_topic)
        check_frame_size(
            depth.shape, idx.depth_size, self.path, f"depth ({o.depth_topic})", "message 0"
        )
        where = f"{self.path}: {o.color_topic} (frame {idx.names[i]})"
        return Frame(
            rgb=LazyImage(idx.color_size, lambda: self._colour(i), where),
            depth=torch.from_numpy(depth),
            K=idx.K.clone(),
            cam_to_world=idx.poses[i].clone(),
            index=i,
            name=idx.names[i],
            rgb_K=None if idx.rgb_K is None else idx.rgb_K.clone(),
        )

    def poses(self) -> Tensor:
        return self.index.poses.clone()

    def intrinsics(self) -> Tensor:
        return self.index.K.expand(len(self), 3, 3).clone()


def _bag_files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.is_file())
    return [path]


class RosbagDataset(Dataset):
    """One bag as one scene (``dataset=rosbag``); see the module docstring and docs/rosbag.md.

    Args:
        path: a ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml`` + ``.db3`` /
            ``.mcap``).
        color_topic … max_frames: ``RosbagOptions``.
        cloud: a ``.ply`` mesh or cloud of the scene (world frame); None = a TSDF mesh fused
            from the frames and cached in ``work_dir``.
        work_dir: folder for what ovmap derives from the bag (the cached TSDF mesh) and
            ``scene.meta["root"]`` (``segmenter=precomputed`` reads ``<work_dir>/masks2d/``);
            None = ``<bag's stem>_ovmap`` beside the bag.
        scene_name: the scene's name; None = the bag's stem.
        tsdf_voxel, tsdf_trunc, max_depth: TSDF fusion's voxel size, truncation and depth
            cut-off (metres), used only without ``cloud``.
    """

    name = "rosbag"

    @checked("dataset")
    def __init__(
        self,
        path: str,
        color_topic: str = "/camera/color/image_raw",
        depth_topic: str = "/camera/aligned_depth_to_color/image_raw",
        camera_info_topic: str = "/camera/color/camera_info",
        depth_camera_info_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str = "map",
        camera_frame: str = "camera_color_optical_frame",
        camera_axes: CameraAxes = "optical",
        tf_topic: str = "/tf",
        tf_static_topic: str = "/tf_static",
        sync_tolerance: Seconds = 0.02,
        pose_tolerance: Seconds | None = None,
        use_header_stamps: bool = True,
        use_projection_matrix: bool = False,
        depth_scale: DepthScale = 1000.0,
        frame_stride: AtLeastOne = 1,
        max_frames: AtLeastOne | None = None,
        cloud: str | None = None,
        work_dir: str | None = None,
        scene_name: str | None = None,
        tsdf_voxel: Metres = 0.02,
        tsdf_trunc: Metres = 0.08,
        max_depth: Metres = 4.0,
    ):
        self.path = Path(path)
        if not self.path.exists():
            raise InputError("bag does not exist", path=self.path)
        self.options = RosbagOptions(
            color_topic=color_topic,
            depth_topic=depth_topic,
            camera_info_topic=camera_info_topic,
            depth_camera_info_topic=depth_camera_info_topic or None,
            pose_topic=pose_topic or None,
            world_frame=world_frame,
            camera_frame=camera_frame,
            camera_axes=camera_axes,
            tf_topic=tf_topic,
            tf_static_topic=tf_static_topic,
            sync_tolerance=float(sync_tolerance),
            pose_tolerance=None if pose_tolerance is None else float(pose_tolerance),
            use_header_stamps=bool(use_header_stamps),
            use_projection_matrix=bool(use_projection_matrix),
            depth_scale=float(depth_scale),
            frame_stride=int(frame_stride),
            max_frames=None if max_frames is None else int(max_frames),
        )
        self.tsdf = {"voxel": float(tsdf_voxel), "trunc": float(tsdf_trunc)}
        self.tsdf["max_depth"] = float(max_depth)
        self.cloud = None if cloud is None else Path(cloud)
        if self.cloud is not None and not self.cloud.is_file():
            raise InputError("cloud (the scene's .ply mesh or cloud) does not exist", self.cloud)
        stem = self.path.stem if self.path.is_file() else self.path.name
        self.work_dir = Path(work_dir) if work_dir else self.path.with_name(f"{stem}_ovmap")
        self.scene = str(scene_name) if scene_name else stem

    def scene_names(self) -> list[str]:
        return [self.scene]

    def frame_source(self, name: str | None = None) -> RosbagFrameSource:
        """The bag's frames (indexed on first use); ``name`` must be the scene's when given."""
        if name is not None and name != self.scene:
            raise InputError(f"unknown scene {name!r}; this bag is scene {self.scene!r}", self.path)
        return RosbagFrameSource(self.path, self.options)

    def _mesh(self, frames: RosbagFrameSource) -> tuple[MeshData, Path, str]:
        if self.cloud is not None:
            mesh = read_mesh(self.cloud)
            return mesh, self.cloud, "mesh" if mesh.faces is not None else "cloud"
        idx = frames.index
        cameras = hashlib.sha1(idx.poses.numpy().tobytes() + idx.K.numpy().tobytes())
        if idx.rgb_K is not None:
            cameras.update(idx.rgb_K.numpy().tobytes())
        key = {
            "bag": str(self.path.resolve()),
            "options": dataclasses.asdict(self.options),
            "frames": idx.names,
            "cameras": cameras.hexdigest(),
        }
        return cached_tsdf_mesh(
            frames,
            self.work_dir,
            self.tsdf["voxel"],
            self.tsdf["trunc"],
            self.tsdf["max_depth"],
            key=key,
            inputs=_bag_files(self.path),
            label=f"rosbag {self.scene}",
            reason="no cloud given",
            log=log,
        )

    def stream(self, name: str) -> Scene | SceneStream:
        """The bag's frames alone (no mesh fused) when no ``cloud`` is given, else the scene."""
        if self.cloud is not None:
            return self.load_scene(name)
        frames = self.frame_source(name)
        return SceneStream(
            self.scene,
            frames,
            {"root": str(self.work_dir), "bag": str(self.path), "live": "no mesh"},
        )

    def load_scene(self, name: str) -> Scene:
        frames = self.frame_source(name)
        idx = frames.index
        mesh, mesh_path, source = self._mesh(frames)
        return Scene(
            name=self.scene,
            points=mesh.points,
            colors=mesh.colors,
            faces=mesh.faces,
            frames=frames,
            meta={
                "root": str(self.work_dir),
                "bag": str(self.path),
                "mesh": str(mesh_path),
                "mesh_source": source,
                "frame_stride": self.options.frame_stride,
                "num_depth_messages": idx.num_depth,
                "dropped": idx.dropped,
            },
        )
