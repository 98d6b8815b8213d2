"""Viewers of live mapping: ``RerunLogger`` streams frames, masks, poses and the growing instance
cloud to a rerun ``.rrd`` file or viewer (``viz=rerun``); ``NullLogger`` does nothing (``viz=none``).

The live loop calls, after each ``LiveMapper.add(frame, masks)``, ``logger.log_frame(frame,
masks, step)``; after each snapshot ``logger.log_map(imap, points, step)``; at the end
``logger.close()``. A written recording opens with ``rerun live.rrd`` (the viewer ships with
``rerun-sdk``: the ``rerun`` command) and reads back with ``rerun.chunk.RrdReader``.

Entities (``step`` on the ``frame`` sequence timeline; world axes right-handed, ``up`` given):

- ``world``: ``ViewCoordinates`` (static).
- ``world/camera``: ``Transform3D`` camera → world (``Frame.cam_to_world``).
- ``world/camera/image``: ``Pinhole`` of the colour camera (``Frame.color_K``, OpenCV axes RDF);
  ``world/camera/image/rgb`` the ``Image``, ``world/camera/image/masks`` the
  ``SegmentationImage`` of ``Masks2D.labels`` (mask ids, 0 = none).
- ``world/camera/depth``: ``Pinhole`` of the depth camera (``Frame.K``) and the ``DepthImage``
  (metres, ``meter=1``); colour and depth may differ in size (ScanNet), hence two pinholes.
- ``world/trajectory``: ``LineStrips3D``, the camera centres so far.
- ``world/map/instances``: ``Points3D`` of the points with an instance, coloured by instance
  (``ovmap.viz.instance_palette``, as the pictures are), ``class_ids`` = instance id, and an
  ``AnnotationContext`` naming each id (``instance 3``) so the viewer shows it on hover.
- ``world/map/unassigned``: ``Points3D`` of the points without one, grey (``show_unassigned``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D, check_tensor
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.utils.extras import require
from ovmap.utils.params import AtLeastOne, checked
from ovmap.viz import instance_palette

if TYPE_CHECKING:
    import rerun

log = logging.getLogger(__name__)

TIMELINE = "frame"
"""The sequence timeline every temporal entity is logged on (``step``)."""

WORLD = "world"
CAMERA = "world/camera"
COLOUR = "world/camera/image"
COLOUR_IMAGE = "world/camera/image/rgb"
MASKS = "world/camera/image/masks"
DEPTH = "world/camera/depth"
TRAJECTORY = "world/trajectory"
INSTANCES = "world/map/instances"
UNASSIGNED = "world/map/unassigned"

UNASSIGNED_GREY = (200, 200, 200)  # instance_palette's colour for points without an instance
_MAX_CLASS_ID = 65535  # rerun's class ids are u16
Up = Literal["+x", "-x", "+y", "-y", "+z", "-z"]
"""``viz.up``: the world axis that points up."""


_UP = {
    "+x": "RIGHT_HAND_X_UP",
    "-x": "RIGHT_HAND_X_DOWN",
    "+y": "RIGHT_HAND_Y_UP",
    "-y": "RIGHT_HAND_Y_DOWN",
    "+z": "RIGHT_HAND_Z_UP",
    "-z": "RIGHT_HAND_Z_DOWN",
}


@runtime_checkable
class LiveLogger(Protocol):
    """What the live loop calls on its viewer (``RerunLogger``, ``NullLogger``)."""

    def log_frame(self, frame: Frame, masks: Masks2D | None, step: int) -> None: ...

    def log_map(self, imap: InstanceMap, points: Tensor | None, step: int) -> None: ...

    def close(self) -> None: ...


class NullLogger:
    """A viewer that shows nothing (``viz=none``): every method returns at once."""

    def log_frame(self, frame: Frame, masks: Masks2D | None, step: int) -> None:
        """Does nothing."""

    def log_map(self, imap: InstanceMap, points: Tensor | None, step: int) -> None:
        """Does nothing."""

    def close(self) -> None:
        """Does nothing."""

    def __enter__(self) -> NullLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subsample_indices(n: int, max_points: int | None, seed: int = 0) -> Tensor:
    """At most ``max_points`` of ``range(n)``, ascending, the same for the same arguments.

    A seeded random subset rather than a stride, so an ordered cloud (object after object) is
    thinned evenly; the same ``n`` gives the same subset at every snapshot, so a cloud of fixed
    size does not flicker between snapshots.

    Args:
        n: points in the cloud.
        max_points: the budget; None = every point.
        seed: seed of the draw.

    Returns:
        (min(n, max_points),) int64 point indices, ascending.

    Example:
        >>> subsample_indices(5, None).tolist(), subsample_indices(5, 3).shape
        ([0, 1, 2, 3, 4], torch.Size([3]))
    """
    if max_points is None or n <= max_points:
        return torch.arange(n, dtype=torch.int64)
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=g)[:max_points].sort().values


def scaled_intrinsics(K: Tensor, downscale: int) -> Tensor:
    """Intrinsics of an image subsampled as ``image[::downscale, ::downscale]``.

    Pixel centres sit at integer coordinates, so kept pixel ``u = downscale·u'``: the first two
    rows of K divide by ``downscale``.

    Args:
        K: (3, 3) intrinsics of the full image.
        downscale: the subsampling step (>= 1).

    Returns:
        (3, 3) float64 intrinsics of the subsampled image.

    Example:
        >>> scaled_intrinsics(torch.tensor([[8.0, 0, 4], [0, 8, 2], [0, 0, 1]]), 2).tolist()
        [[4.0, 0.0, 2.0], [0.0, 4.0, 1.0], [0.0, 0.0, 1.0]]
    """
    out = K.detach().to("cpu", torch.float64).clone()
    out[:2] /= downscale
    return out


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _rerun() -> Any:
    # Imported on first use: ``ovmap`` runs with viz=none (and the config schemas, which import
    # this module) never pay for it.
    return require("rerun", "ovmap-live viz=rerun")


class RerunLogger:
    """Logs live mapping with rerun-sdk to a ``.rrd`` file, a running viewer, or a spawned one.

    Uses its own ``rerun.RecordingStream`` (never the global one), so several loggers (tests,
    two scenes) do not mix. The entities are listed in this module's docstring. rerun's own
    switch holds: with ``RERUN=off`` in the environment nothing is written.

    Args:
        path: the ``.rrd`` file to write (overwritten; its folder must exist); None = no file.
            Open it with ``rerun <path>``. The file is complete once ``close`` returns.
        connect: URL of a running viewer to stream to (``rerun+http://127.0.0.1:9876/relay``,
            what a bare ``rerun`` listens on); None = none.
        spawn: start a viewer (the ``rerun`` command) on port 9876 and stream to it.
        app_id: the application id the viewer files the recording under.
        image_stride: log the images (colour, depth, masks) of every ``image_stride``-th
            ``log_frame`` call, the first included; poses and the trajectory every call.
        downscale: keep every ``downscale``-th pixel of each image (intrinsics scaled to match).
        max_points: most points of the instance cloud logged per snapshot (a seeded subset,
            ``subsample_indices``); None = all.
        show_unassigned: log the points without an instance, grey; else leave them out.
        point_radius: radius of the cloud's points, metres (negative: UI points, rerun's rule).
        image_plane_distance: how far from the camera the viewer draws the image plane, metres.
        up: the world's up axis, ``+z`` (ScanNet, Replica, the synthetic rooms) ... ``-y``.
        max_trajectory: camera centres the trajectory keeps; beyond, every other old one is
            dropped (each frame logs the whole strip, so it stays this short).
        flush_timeout: seconds ``close`` waits for a viewer to take the data (the file is
            written either way).

    Raises:
        InputError: nowhere to write, a folder that does not exist, a path that cannot be
            written, a URL rerun does not accept, or a bad option.

    Example::

        logger = RerunLogger("live.rrd")
        for step, frame in enumerate(stream):
            live.add(frame, masks := segmenter(frame))
            logger.log_frame(frame, masks, step)
            if step % 10 == 0:
                logger.log_map(live.snapshot(), None, step)
        logger.close()  # then: rerun live.rrd
    """

    @checked("viz")
    def __init__(
        self,
        path: str | None = "live.rrd",
        connect: str | None = None,
        spawn: bool = False,
        app_id: str = "ovmap-live",
        image_stride: AtLeastOne = 1,
        downscale: AtLeastOne = 1,
        max_points: AtLeastOne | None = 200_000,
        show_unassigned: bool = True,
        point_radius: float = 0.01,
        image_plane_distance: float = 0.2,
        up: Up = "+z",
        max_trajectory: AtLeastOne = 2000,
        flush_timeout: float = 10.0,
    ):
        if path is None and connect is None and not spawn:
            raise InputError("RerunLogger has nowhere to write: give path, connect or spawn=true")
        if connect is not None and spawn:
            raise InputError("RerunLogger: give connect (a running viewer) or spawn, not both")
        self.image_stride = image_stride
        self.downscale = downscale
        self.max_points = max_points
        self.show_unassigned = show_unassigned
        self.point_radius = float(point_radius)
        self.image_plane_distance = float(image_plane_distance)
        self.max_trajectory = max_trajectory
        self.flush_timeout = float(flush_timeout)
        self.path = None if path is None else Path(path).expanduser()
        self.closed = False
        self._frames_logged = 0
        self._centres: list[np.ndarray] = []

        rr = _rerun()
        sinks = []
        if self.path is not None:
            sinks.append(self._file_sink(rr, self.path))
        if spawn:
            connect = "rerun+http://127.0.0.1:9876/relay"  # where rerun's spawn listens
        if connect is not None:
            try:
                sinks.append(rr.GrpcSink(connect))
            except (RuntimeError, ValueError) as exc:
                raise InputError(
                    f"RerunLogger: viewer URL {connect!r} not accepted ({exc})"
                ) from exc
        self.recording: rerun.RecordingStream = rr.RecordingStream(app_id)
        if spawn:
            self.recording.spawn(connect=False)
        self.recording.set_sinks(*sinks)
        self.recording.log(WORLD, getattr(rr.ViewCoordinates, _UP[up]), static=True)

    @staticmethod
    def _file_sink(rr: Any, path: Path) -> Any:
        if not path.parent.is_dir():
            raise InputError(
                f"the folder of the rerun recording does not exist ({path.parent})", path=path
            )
        if path.is_dir():
            raise InputError("the rerun recording's path is a folder, not a file", path=path)
        try:
            return rr.FileSink(str(path))
        except (RuntimeError, OSError) as exc:
            raise InputError(f"cannot write the rerun recording ({exc})", path=path) from exc

    def _start(self, step: int, what: str) -> Any:
        if self.closed:
            raise InputError(f"RerunLogger.{what}: the logger is closed")
        if isinstance(step, bool) or not isinstance(step, int | np.integer):
            raise InputError(f"RerunLogger.{what}: step must be an int; got {type(step).__name__}")
        self.recording.set_time(TIMELINE, sequence=int(step))
        return _rerun()

    def log_frame(self, frame: Frame, masks: Masks2D | None, step: int) -> None:
        """Logs the frame's pose, the trajectory so far and (every ``image_stride``-th call)
        its colour, depth and masks at time ``step``.

        Args:
            frame: the posed RGB-D frame (``cam_to_world`` OpenCV axes).
            masks: its 2D masks at colour resolution; None = no masks to show.
            step: position on the ``frame`` timeline.

        Raises:
            InputError: masks not of the colour image's size, a step that is no int, or the
                logger closed.
        """
        rr = self._start(step, "log_frame")
        if masks is not None and tuple(masks.labels.shape) != frame.color_size:
            raise InputError(
                f"RerunLogger.log_frame: masks must have the colour image's size "
                f"{frame.color_size}; got {tuple(masks.labels.shape)}"
            )
        pose = _numpy(frame.cam_to_world).astype(np.float64)
        rec = self.recording
        rec.log(CAMERA, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self._centres.append(pose[:3, 3].copy())
        if len(self._centres) > self.max_trajectory:
            self._centres = self._centres[:-1:2] + self._centres[-1:]
        rec.log(TRAJECTORY, rr.LineStrips3D([np.stack(self._centres)]))

        show_images = self._frames_logged % self.image_stride == 0
        self._frames_logged += 1
        if not show_images:
            return
        d = self.downscale
        rgb = _numpy(frame.rgb[::d, ::d])
        rec.log(COLOUR, self._pinhole(rr, frame.color_K, rgb.shape[:2]))
        rec.log(COLOUR_IMAGE, rr.Image(rgb, color_model="RGB"))
        if masks is not None:
            labels = _numpy(masks.labels[::d, ::d])
            dtype = np.uint16 if masks.num_masks <= _MAX_CLASS_ID else np.uint32
            rec.log(MASKS, rr.SegmentationImage(labels.astype(dtype)))
        depth = _numpy(frame.depth[::d, ::d])
        rec.log(DEPTH, self._pinhole(rr, frame.K, depth.shape))
        rec.log(DEPTH, rr.DepthImage(depth, meter=1.0))

    def _pinhole(self, rr: Any, K: Tensor, size: tuple[int, int]) -> Any:
        return rr.Pinhole(
            image_from_camera=_numpy(scaled_intrinsics(K, self.downscale)),
            resolution=[int(size[1]), int(size[0])],  # width, height
            camera_xyz=rr.ViewCoordinates.RDF,  # OpenCV: x right, y down, z forward
            image_plane_distance=self.image_plane_distance,
        )

    def log_map(self, imap: InstanceMap, points: Tensor | None, step: int) -> None:
        """Logs the instance cloud of a snapshot at time ``step``.

        Args:
            imap: the snapshot (``LiveMapper.snapshot()``).
            points: (N, 3) float32 metres, the cloud to draw, one point per
                ``imap.point_instance`` entry; None = ``imap.points``.
            step: position on the ``frame`` timeline.

        Raises:
            InputError: ``points`` not (N, 3) for the map's N, more instances than rerun's class
                ids hold (65536), a step that is no int, or the logger closed.
        """
        rr = self._start(step, "log_map")
        n = int(imap.point_instance.shape[0])
        if points is None:
            points = imap.points
        check_tensor(
            "points", points, (n, 3), (torch.float32, torch.float64), "RerunLogger.log_map"
        )
        k = imap.num_instances
        if k > _MAX_CLASS_ID + 1:
            raise InputError(
                f"RerunLogger.log_map: rerun's class ids hold 65536 instances; the map has {k}"
            )
        keep = subsample_indices(n, self.max_points)
        ids = imap.point_instance.detach().cpu()[keep]  # (P,)
        xyz = _numpy(points.detach().cpu()[keep]).astype(np.float32)  # (P, 3)
        table = instance_palette(torch.arange(k))  # (K, 3): the pictures' colours (ovmap.viz)
        rec = self.recording
        rec.log(
            INSTANCES,
            rr.AnnotationContext(
                [(i, f"instance {i}", tuple(c)) for i, c in enumerate(table.tolist())]
            ),
        )
        has = ids >= 0
        rec.log(
            INSTANCES,
            rr.Points3D(
                xyz[_numpy(has)],
                colors=_numpy(table[ids[has]]),
                class_ids=_numpy(ids[has]).astype(np.uint16),
                radii=self.point_radius,
            ),
        )
        if self.show_unassigned:
            rec.log(
                UNASSIGNED,
                rr.Points3D(xyz[_numpy(~has)], colors=UNASSIGNED_GREY, radii=self.point_radius),
            )

    def close(self) -> None:
        """Flushes everything logged and closes the file and connections (idempotent).

        A viewer that does not take the data within ``flush_timeout`` is warned about; the file
        is complete either way.
        """
        if self.closed:
            return
        self.closed = True
        try:
            self.recording.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:  # a viewer that went away or never listened
            log.warning("rerun: not everything reached the viewer (%s)", exc)
        self.recording.disconnect()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_logger(cfg: Any = None) -> LiveLogger:
    """The viewer a ``viz`` config node names (``conf/viz/none.yaml``, ``conf/viz/rerun.yaml``).

    Args:
        cfg: the composed ``viz`` node (``_target_`` and its keys); None = ``NullLogger``.

    Raises:
        InputError: the node builds something that is not a live logger.

    Example:
        >>> type(build_logger(None)).__name__
        'NullLogger'
    """
    if cfg is None:
        return NullLogger()
    from hydra.utils import instantiate

    logger = instantiate(cfg)
    if not isinstance(logger, LiveLogger):
        raise InputError(
            f"viz: {type(logger).__name__} is no live logger (log_frame, log_map, close)"
        )
    return logger
