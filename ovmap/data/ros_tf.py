"""Timed rigid transforms as ROS records them: pose tracks interpolated in time, and a tf tree whose
chain between two frames is composed at any time (what ``dataset=rosbag`` reads from ``/tf``).

Conventions: quaternions are ROS's ``(x, y, z, w)``; times are int64 nanoseconds; a transform
``parent → child`` maps child coordinates into the parent frame (``T_parent_child``, as a
``geometry_msgs/TransformStamped`` with ``header.frame_id = parent``). Everything is float64.

Interpolation rule (one for tf edges and pose topics): a track's pose at time t is interpolated
between the two samples around t (translation linearly, rotation by slerp); before the first or
after the last sample it is that end sample. The *gap* is the distance from t to the nearest
sample; callers drop a time whose gap exceeds their tolerance, so a pose is never extrapolated or
bridged across a dropout further than the tolerance. Static transforms have gap 0 at any time.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from ovmap.errors import InputError

BODY_TO_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""(4, 4) pose of a camera's optical frame (x right, y down, z forward, OpenCV) in its ROS body
frame (x forward, y left, z up, REP 103): ``T_world_optical = T_world_body @ BODY_TO_OPTICAL``.
The columns are the optical axes in body coordinates (the ``camera_link → *_optical_frame``
static transform of ROS camera drivers, rpy = (−π/2, 0, −π/2))."""


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    Args:
        q: (..., 4) quaternions (x, y, z, w), normalised here.

    Returns:
        (..., 3, 3) float64 rotations.

    Example:
        >>> R = quaternion_to_matrix(np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]))  # 90° about z
        >>> (R @ [1.0, 0.0, 0.0]).round(6).tolist() == [0.0, 1.0, 0.0]
        True
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotation matrices (Shepperd's method, w >= 0).

    Args:
        R: (..., 3, 3) rotations.

    Returns:
        (..., 4) float64.

    Example:
        >>> matrix_to_quaternion(np.eye(3)).tolist()
        [0.0, 0.0, 0.0, 1.0]
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for k, r in enumerate(m):
        trace = r[0, 0] + r[1, 1] + r[2, 2]
        if trace > 0:
            s = 2.0 * np.sqrt(trace + 1.0)
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        else:
            i = int(np.argmax([r[0, 0], r[1, 1], r[2, 2]]))
            j, n = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[n, n])
            q = [0.0, 0.0, 0.0, (r[n, j] - r[j, n]) / s]
            q[i], q[j], q[n] = s / 4, (r[j, i] + r[i, j]) / s, (r[n, i] + r[i, n]) / s
        q = np.asarray(q)
        out[k] = q if q[3] >= 0 else -q
    return out.reshape(*R.shape[:-2], 4)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, the short way round.

    Args:
        q0, q1: (T, 4) unit quaternions (x, y, z, w).
        w: (T,) weights in [0, 1]; 0 gives ``q0``, 1 gives ``q1`` exactly.

    Returns:
        (T, 4) float64 unit quaternions.

    Example:
        >>> slerp(np.array([[0, 0, 0, 1.0]]), np.array([[0, 0, 1.0, 0]]), np.array([0.5]))
        array([[0.        , 0.        , 0.70710678, 0.70710678]])
    """
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64).copy()
    w = np.asarray(w, np.float64)[:, None]  # (T, 1)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)  # (T, 1)
    q1 = np.where(dot < 0, -q1, q1)  # q and -q are one rotation: take the nearer
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-6  # (almost) the same rotation: a normalised lerp is exact enough
    safe = np.where(near, 1.0, sin)
    a = np.where(near, 1.0 - w, np.sin((1.0 - w) * theta) / safe)
    b = np.where(near, w, np.sin(w * theta) / safe)
    out = a * q0 + b * q1
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    out = np.where(w == 0, q0, out)
    return np.where(w == 1, q1, out)


def rigid(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(..., 4, 4) float64 transforms from (..., 3) translations and (..., 4) quaternions."""
    t = np.asarray(translation, dtype=np.float64)
    out = np.zeros((*t.shape[:-1], 4, 4))
    out[..., :3, :3] = quaternion_to_matrix(quaternion)
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverses of rigid transforms (``Rᵀ``, ``−Rᵀt``)."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


class PoseTrack:
    """Timed samples of one rigid transform, interpolated at any time (the module's rule).

    Samples are added in any order; ``at`` sorts them once. A static track (one sample, time
    irrelevant) has gap 0 everywhere.

    Example:
        >>> track = PoseTrack()
        >>> track.add(0, [0.0, 0, 0], [0, 0, 0, 1.0]); track.add(10, [1.0, 0, 0], [0, 0, 0, 1.0])
        >>> poses, gaps = track.at(np.array([5, 12]))
        >>> poses[:, 0, 3].tolist(), gaps.tolist()
        ([0.5, 1.0], [5e-09, 2e-09])
    """

    def __init__(self, static: bool = False):
        self.static = static
        self._stamps: list[int] = []
        self._t: list[Sequence[float]] = []
        self._q: list[Sequence[float]] = []
        self._sorted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, translation: Sequence[float], quaternion: Sequence[float]) -> None:
        """Adds a sample; a static track keeps only the latest one."""
        if self.static:
            self._stamps, self._t, self._q = [], [], []
        self._stamps.append(int(stamp_ns))
        self._t.append(translation)
        self._q.append(quaternion)
        self._sorted = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._sorted is None:
            stamps = np.asarray(self._stamps, dtype=np.int64)
            order = np.argsort(stamps, kind="stable")
            q = np.asarray(self._q, dtype=np.float64).reshape(-1, 4)[order]
            q /= np.linalg.norm(q, axis=-1, keepdims=True)
            t = np.asarray(self._t, dtype=np.float64).reshape(-1, 3)[order]
            self._sorted = (stamps[order], t, q)
        return self._sorted

    def span(self) -> tuple[int, int]:
        """(first, last) sample time in ns."""
        stamps = self._arrays()[0]
        return int(stamps[0]), int(stamps[-1])

    def at(self, times_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The transform at each time, and the gap to the nearest sample.

        Args:
            times_ns: (T,) int64 nanoseconds.

        Returns:
            (poses (T, 4, 4) float64, gaps (T,) float64 seconds; inf for an empty track).
        """
        times = np.asarray(times_ns, dtype=np.int64)
        n = times.shape[0]
        if not self._stamps:
            return np.tile(np.eye(4), (n, 1, 1)), np.full(n, np.inf)
        stamps, t, q = self._arrays()
        if self.static:
            return np.tile(rigid(t[-1], q[-1]), (n, 1, 1)), np.zeros(n)
        s = stamps.shape[0]
        i = np.searchsorted(stamps, times, side="left")  # stamps[i-1] < time <= stamps[i]
        lo, hi = np.clip(i - 1, 0, s - 1), np.clip(i, 0, s - 1)
        span = (stamps[hi] - stamps[lo]).astype(np.float64)
        w = np.where(span > 0, (times - stamps[lo]) / np.where(span > 0, span, 1.0), 0.0)
        w = w.clip(0.0, 1.0)  # outside the samples: the end sample (lo == hi)
        gaps = np.minimum(np.abs(times - stamps[lo]), np.abs(stamps[hi] - times)) * 1e-9
        trans = t[lo] + w[:, None] * (t[hi] - t[lo])  # (T, 3)
        rot = slerp(q[lo], q[hi], w)  # (T, 4)
        return rigid(trans, rot), gaps


class TfTree:
    """The transforms of ``/tf`` and ``/tf_static``: one ``PoseTrack`` per ``parent → child``
    edge, and the chain between any two connected frames composed at given times.

    Example:
        >>> tree = TfTree()
        >>> tree.add("map", "base", 0, [1.0, 0, 0], [0, 0, 0, 1.0], static=True)
        >>> tree.add("base", "cam", 0, [0, 2.0, 0], [0, 0, 0, 1.0], static=True)
        >>> poses, gaps = tree.lookup("map", "cam", np.array([7]))
        >>> poses[0, :3, 3].tolist(), tree.lookup("cam", "map", np.array([7]))[0][0, :3, 3].tolist()
        ([1.0, 2.0, 0.0], [-1.0, -2.0, 0.0])
    """

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], PoseTrack] = {}

    @staticmethod
    def clean(frame_id: str) -> str:
        """A frame id without ROS 1's leading ``/`` (tf2 ignores it too)."""
        return frame_id.strip().lstrip("/")

    def add(
        self,
        parent: str,
        child: str,
        stamp_ns: int,
        translation: Sequence[float],
        quaternion: Sequence[float],
        static: bool = False,
    ) -> None:
        """Adds one transform sample of ``parent → child`` (``T_parent_child``)."""
        key = (self.clean(parent), self.clean(child))
        track = self.edges.get(key)
        if track is None or (track.static and not static):
            track = self.edges[key] = PoseTrack(static=static)
        elif static and not track.static:
            return  # an edge published on /tf keeps its timed samples
        track.add(stamp_ns, translation, quaternion)

    def frames(self) -> list[str]:
        """Every frame id seen, sorted."""
        return sorted({f for edge in self.edges for f in edge})

    def path(self, source: str, target: str) -> list[tuple[str, str, bool]] | None:
        """The edges from ``source`` to ``target`` as ``(parent, child, forward)``, ``forward``
        when walked parent → child; ``[]`` when they are one frame, None when not connected."""
        source, target = self.clean(source), self.clean(target)
        if source == target:
            return []
        neighbours: dict[str, list[tuple[str, tuple[str, str, bool]]]] = {}
        for parent, child in self.edges:
            neighbours.setdefault(parent, []).append((child, (parent, child, True)))
            neighbours.setdefault(child, []).append((parent, (parent, child, False)))
        previous: dict[str, tuple[str, tuple[str, str, bool]] | None] = {source: None}
        queue = deque([source])
        while queue:
            frame = queue.popleft()
            if frame == target:
                steps = []
                while previous[frame] is not None:
                    frame, step = previous[frame]  # type: ignore[misc]
                    steps.append(step)
                return steps[::-1]
            for other, step in neighbours.get(frame, []):
                if other not in previous:
                    previous[other] = (frame, step)
                    queue.append(other)
        return None

    def lookup(
        self, target: str, source: str, times_ns: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``T_target_source`` at each time (``source`` coordinates into ``target``), composed
        through every frame between them.

        Args:
            target: e.g. the world frame; source: e.g. the camera's optical frame.
            times_ns: (T,) int64.

        Returns:
            (poses (T, 4, 4) float64, gaps (T,) float64 seconds: the largest gap of any timed
            edge on the chain).

        Raises:
            InputError: the frames are not connected (the message lists the frames seen).
        """
        steps = self.path(target, source)
        if steps is None:
            raise InputError(
                f"no tf path from {self.clean(target)!r} to {self.clean(source)!r}; "
                + self.describe()
            )
        n = np.asarray(times_ns).shape[0]
        poses, gaps = np.tile(np.eye(4), (n, 1, 1)), np.zeros(n)
        for parent, child, forward in steps:
            edge, edge_gaps = self.edges[(parent, child)].at(times_ns)
            poses = poses @ (edge if forward else invert_rigid(edge))
            gaps = np.maximum(gaps, edge_gaps)
        return poses, gaps

    def describe(self, limit: int = 40) -> str:
        """The frames and edges seen, for error messages."""
        if not self.edges:
            return "no transforms were seen"
        edges = [f"{p} → {c}{' (static)' if t.static else ''}" for (p, c), t in self.edges.items()]
        more = f" … and {len(edges) - limit} more" if len(edges) > limit else ""
        return f"frames seen: {', '.join(self.frames())}; edges: {', '.join(edges[:limit])}{more}"
