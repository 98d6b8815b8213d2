"""The depth stage: which depth the lift uses per frame batch (raw, synthetic or supplemented)."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Annotated, Literal

import torch
from torch import Tensor

from ovmap.data.types import Frame, Scene
from ovmap.errors import InputError
from ovmap.ops.dense_cloud import fuse_dense_cloud, render_points_one_pixel, round_depth_mm
from ovmap.ops.depth import (
    SupplementRule,
    estimate_point_spacing,
    render_synthetic_depth,
    supplement_depth,
)
from ovmap.ops.geometry import vertex_normals
from ovmap.utils.params import Backend, Range, checked, choices

DepthMode = Literal["raw", "synthetic", "supplemented"]
MODES = choices(DepthMode)
DepthSource = Literal["splat", "release_cloud"]
SOURCES = choices(DepthSource)
"""Where synthetic depth comes from: the scene cloud splatted (``render_synthetic_depth``) or
the released code's dense cloud of filtered raw depth, one pixel per point
(``ovmap.ops.dense_cloud``)."""

log = logging.getLogger(__name__)


class DepthStage:
    """Gives the lift its depth: the sensor's I_d, the cloud's I_d' or I_sd (paper eq. 1).

    Synthetic depth is rendered at each frame's depth resolution, with its depth intrinsics
    ``frame.K`` and pose, from one of two sources (``source``):

    - ``splat`` (default): the scene cloud splatted (``render_synthetic_depth``). It needs the
      cloud's point spacing and, for tangent-plane depth, normals: ``prepare(scene)`` (called
      once per scene by the pipeline) estimates the spacing when ``spacing`` is None and takes
      vertex normals from the mesh faces; both are cached for that scene's points (also when
      they come back moved to another device). A call with points ``prepare`` has not seen
      estimates the spacing from the bare cloud then and there (no normals: flat splats).
    - ``release_cloud``: the released code's synthetic depth. ``prepare(scene)`` reads every
      ``cloud_stride``-th of the scene's frames (the frames the pipeline lifts, after
      ``dataset.frame_stride``: frames 0, s, 2s, ...), skipping frames whose pose is not finite
      with a warning; on the first render their raw depth is fused into a dense cloud
      (``fuse_dense_cloud``: world z <= ``cloud_max_z``, open3d's statistical and radius outlier
      removals per frame, points within ``cloud_distance`` of the scene cloud), which is drawn
      one pixel per point with a z-buffer (``render_points_one_pixel``). The splat settings do
      not apply. Needs ``prepare(scene)`` with the cloud it renders for; a growing cloud
      (``prepare_cloud``) has no frames to fuse and is refused.

    Args:
        mode: ``raw``, ``synthetic`` or ``supplemented``.
        spacing: the cloud's point spacing in metres; None = estimated per scene.
        splat_scale: splat radius in units of the spacing (1 covers half the spacing after the
            power-of-two rounding; 1.5 also grids turned in the image, see
            ``render_synthetic_depth``).
        close: trim the splats' overhang over farther surfaces (morphological closing).
        use_normals: tangent-plane depth from mesh vertex normals when the scene has faces.
        max_radius_px: largest splat radius in pixels.
        cache_dir: where the job keeps this stage's synthetic depth (``depth.cache_dir``, which
            the depth configs set to the top-level ``cache_dir``). The stage only carries it: the
            job wraps the stage in ``ovmap.caches.CachingDepth`` when it is set.
        rule: how ``supplemented`` combines the two (``supplement_depth``): ``paper`` (eq. 1 as
            written: synthetic where raw is 0 or synthetic is 0) or ``fill_holes`` (the released
            code: synthetic only where raw is 0). Applied to the synthetic depth
            (``from_synthetic``), so a cache of it serves both rules; the other modes ignore it.
        backend: how the splat runs (``ovmap.ops.render.render_point_depth``): ``auto`` (the
            numba kernel on the CPU, tensor ops on a GPU), ``numba`` or ``torch`` (the tensor
            ops on the CPU too: the splat as it was before the numba kernel).
        source: ``splat`` or ``release_cloud`` (above).
        cloud_stride: ``release_cloud`` fuses every this many of the scene's frames (the
            release: every 10th of the frames it processes).
        cloud_max_z: ``release_cloud`` keeps a frame's points up to this WORLD z, metres (the
            release: 3; a height in a z-up scan, not a camera distance; ``.inf`` keeps all).
        cloud_distance: ``release_cloud`` keeps dense points at most this far from the scene
            cloud, metres (the release: 0.08).
        round_mm: truncate synthetic depth to whole millimetres, as the release's uint16 PNG
            cache of it does on every run after the first (``round_depth_mm``); either source.
        cloud_depth_scale: ``release_cloud``: the raw depth images' units per metre (ScanNet
            1000), so the fused frames' float32 depth is re-read as the release reads its uint16
            PNGs (``d / 1000.0`` in float64); None = as given (≈1e-7 relative off).

    Example:
        >>> stage = DepthStage("raw")
        >>> f = Frame(torch.zeros(2, 2, 3, dtype=torch.uint8), torch.ones(2, 2), torch.eye(3), torch.eye(4), 0)
        >>> stage(torch.zeros(1, 3), [f, f]).shape
        torch.Size([2, 2, 2])
    """

    @checked("depth")
    def __init__(
        self,
        mode: DepthMode = "supplemented",
        spacing: Annotated[float, Range(gt=0, what="metres")] | None = None,
        splat_scale: Annotated[float, Range(gt=0)] = 1.0,
        close: bool = True,
        use_normals: bool = True,
        max_radius_px: Annotated[int, Range(ge=1)] = 64,
        cache_dir: str | None = None,
        rule: SupplementRule = "paper",
        backend: Backend = "auto",
        source: DepthSource = "splat",
        cloud_stride: Annotated[int, Range(ge=1)] = 10,
        cloud_max_z: Annotated[float, Range(what="of metres (inf = no cut)")] = 3.0,
        cloud_distance: Annotated[float, Range(gt=0, what="metres")] = 0.08,
        round_mm: bool = False,
        cloud_depth_scale: Annotated[float, Range(gt=0)] | None = None,
    ):
        if not isinstance(round_mm, bool):
            raise InputError(f"depth.round_mm must be true or false; got {round_mm!r}")
        self.cloud_depth_scale = None if cloud_depth_scale is None else float(cloud_depth_scale)
        self.source = source
        self.cloud_stride = cloud_stride
        self.cloud_max_z = float(cloud_max_z)
        self.cloud_distance = float(cloud_distance)
        self.round_mm = round_mm
        self.backend = backend
        self.mode = mode
        self.rule = rule
        self.spacing = spacing
        self.splat_scale = float(splat_scale)
        self.close = bool(close)
        self.use_normals = bool(use_normals)
        self.max_radius_px = int(max_radius_px)
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._points: Tensor | None = None  # the cloud the spacing and normals belong to
        self._spacing: float | None = None
        self._normals: Tensor | None = None
        self._cloud_frames: _CloudFrames | None = None  # release_cloud: what the cloud fuses
        self._dense: Tensor | None = None  # release_cloud: (D, 3) float64, fused on first use

    def prepare(self, scene: Scene) -> None:
        """Estimates and caches the spacing (when not given) and normals of ``scene``'s cloud;
        with ``source=release_cloud``, reads the frames its dense cloud fuses instead."""
        if self.mode == "raw":
            return
        if self.source == "release_cloud":
            self._points = scene.points
            self._spacing = self._normals = self._dense = None
            self._cloud_frames = _CloudFrames.read(scene, self.cloud_stride)
            return
        self._points = scene.points
        self._spacing = (
            float(self.spacing)
            if self.spacing is not None
            else estimate_point_spacing(scene.points, scene.faces)
        )
        self._normals = None
        if self.use_normals and scene.faces is not None and scene.faces.numel():
            self._normals = vertex_normals(scene.points, scene.faces)

    def prepare_cloud(self, points: Tensor, spacing: float, normals: Tensor | None = None) -> None:
        """Prepares the stage for ``points`` with a known spacing (and normals, None = flat
        splats), as ``prepare`` does for a scene: a cloud that grows between calls (live mapping
        without a prior, ``ovmap.live``) is prepared again for each frame, without estimating
        its spacing. ``depth.spacing``, when set, still takes precedence.

        Raises:
            InputError: ``source=release_cloud``, whose dense cloud fuses a scene's frames.
        """
        if self.source == "release_cloud":
            raise InputError(
                "depth.source=release_cloud fuses its dense cloud from a whole scene's frames "
                "and scan (prepare(scene)); a cloud that grows frame by frame (live mapping "
                "without a prior, a scene stream) has neither: use depth.source=splat"
            )
        if self.mode == "raw":
            return
        self._points = points
        self._spacing = float(self.spacing) if self.spacing is not None else float(spacing)
        self._normals = normals if self.use_normals else None

    def cache_key(self) -> str:
        """What the synthetic depth of the prepared cloud depends on besides the cloud and the
        cameras: the spacing, the splat settings, whether normals are used (after ``prepare``)
        and, on the CPU, the splat's implementation; with ``source=release_cloud`` instead its
        settings and a digest of the fused frames (names, depth, intrinsics, poses). Rounding to
        millimetres is appended when on. Not the mode or the rule: those are applied to the
        synthetic depth. The default settings give the key they always gave."""
        if self.source == "release_cloud":
            digest = None if self._cloud_frames is None else self._cloud_frames.digest
            key: tuple = (
                "release_cloud-np",  # rendered in numpy in the release's order
                self.cloud_stride,
                self.cloud_max_z,
                self.cloud_distance,
                self.cloud_depth_scale,
                digest,
            )
            return repr((*key, "round_mm") if self.round_mm else key)
        key = (
            self._spacing,
            self.splat_scale,
            self.close,
            self._normals is not None,
            self.max_radius_px,
        )
        if self._points is not None and self._points.device.type == "cpu":
            if self.backend != "torch":  # the numba kernel's renders are not the torch path's
                key = (*key, "numba-f64")  # (caches of the torch path keep their old key)
        if self.round_mm:
            key = (*key, "round_mm")
        return repr(key)

    def cache_key_legend(self) -> str:
        """What the fields of ``cache_key()`` are, for a cache folder's ``cache_key.txt``."""
        if self.source == "release_cloud":
            return (
                "(release_cloud, cloud_stride, cloud_max_z, cloud_distance, cloud_depth_scale, "
                "fused frames sha1"
                "[, round_mm])"
            )
        return "(spacing, splat_scale, close, normals, max_radius_px[, CPU kernel][, round_mm])"

    def _cloud(self, points: Tensor) -> tuple[float, Tensor | None]:
        if not same_cloud(self._points, points):  # not prepared for this cloud: estimate now
            self._points = points
            self._spacing = (
                float(self.spacing) if self.spacing is not None else estimate_point_spacing(points)
            )
            self._normals = None
        assert self._spacing is not None
        normals = self._normals
        if normals is not None and normals.device != points.device:
            normals = self._normals = normals.to(points.device)
        return self._spacing, normals

    def synthetic(self, points: Tensor, frames: list[Frame]) -> Tensor:
        """The synthetic depth I_d' of a batch of frames, splatted from ``points`` (or drawn
        from the dense cloud fused for them, ``source=release_cloud``), rounded to millimetres
        when ``round_mm``.

        Args:
            points: (N, 3) scene cloud P, metres.
            frames: B frames sharing one depth size (H, W) (``depth_size``).

        Returns:
            (B, H, W) float32 metres, 0 = no point, on ``points``' device.

        Raises:
            InputError: ``release_cloud`` for a cloud ``prepare(scene)`` has not seen.
        """
        if self.source == "release_cloud":
            depth = self._release_render(points, frames)  # (B, H, W) float64
        else:
            depth = self._splat(points, frames)  # (B, H, W) float32
        if self.round_mm:
            depth = round_depth_mm(depth)
        return depth.to(torch.float32)

    def _release_render(self, points: Tensor, frames: list[Frame]) -> Tensor:
        if self._cloud_frames is None or not same_cloud(self._points, points):
            raise InputError(
                "depth.source=release_cloud draws the dense cloud fused from a scene's frames: "
                "call prepare(scene) with the scene whose cloud is rendered first"
            )
        if self._dense is None:
            self._dense = self._cloud_frames.fuse(
                self._points, self.cloud_max_z, self.cloud_distance, self.cloud_depth_scale
            )
        if self._dense.device != points.device:
            self._dense = self._dense.to(points.device)
        K = torch.stack([f.K for f in frames]).to(device=points.device, dtype=torch.float64)
        c2w = torch.stack([f.cam_to_world for f in frames]).to(points.device, torch.float64)
        return render_points_one_pixel(self._dense, K, c2w, frames[0].image_size)

    def _splat(self, points: Tensor, frames: list[Frame]) -> Tensor:
        spacing, normals = self._cloud(points)
        K = torch.stack([f.K for f in frames]).to(device=points.device, dtype=points.dtype)
        c2w = torch.stack([f.cam_to_world for f in frames]).to(
            device=points.device, dtype=points.dtype
        )
        return render_synthetic_depth(
            points,
            K,
            c2w,
            frames[0].image_size,
            spacing,
            normals=normals,
            splat_scale=self.splat_scale,
            close=self.close,
            max_radius_px=self.max_radius_px,
            backend=self.backend if points.device.type == "cpu" else "auto",
        )

    def from_synthetic(self, frames: list[Frame], synthetic: Tensor) -> Tensor:
        """The depth the lift uses in ``synthetic`` or ``supplemented`` mode, given the frames'
        synthetic depth (B, H, W); float32 metres on ``synthetic``'s device."""
        if self.mode == "synthetic":
            return synthetic
        raw = self._raw(frames, synthetic.device)
        return supplement_depth(raw, synthetic, self.rule)

    @staticmethod
    def depth_size(frames: list[Frame]) -> tuple[int, int]:
        """The depth size (H, W) a batch shares; raises ``InputError`` for an empty batch or
        frames of different sizes."""
        if not frames:
            raise InputError("the depth stage needs at least one frame")
        size = frames[0].image_size
        if any(f.image_size != size for f in frames):
            sizes = sorted({f.image_size for f in frames})
            raise InputError(f"all frames of a depth batch must share the depth size; got {sizes}")
        return size

    @staticmethod
    def _raw(frames: list[Frame], device: torch.device) -> Tensor:
        return torch.stack([f.depth for f in frames]).to(device=device, dtype=torch.float32)

    def __call__(self, points: Tensor, frames: list[Frame]) -> Tensor:
        """Depth of a batch of frames.

        Args:
            points: (N, 3) scene cloud P, metres.
            frames: B frames sharing one depth size (H, W).

        Returns:
            (B, H, W) float32 metres, 0 = invalid, on ``points``' device. A frame may come back
            all zero (raw mode, a frame without depth); the pipeline skips such frames.
        """
        self.depth_size(frames)
        if self.mode == "raw":
            return self._raw(frames, points.device)
        return self.from_synthetic(frames, self.synthetic(points, frames))  # (B, H, W)


class _CloudFrames:
    """The raw depth, intrinsics and poses of the frames a ``release_cloud`` dense cloud fuses,
    held from ``prepare`` to the first render (so a fully cached scene never fuses), with a
    digest of them for the cache key.

    Attributes:
        depths: B (H, W) float32 metres, CPU.
        K: B (3, 3) depth intrinsics.
        poses: B (4, 4) camera-to-world, all finite.
        digest: sha1 over the frames' names, depth, intrinsics and poses.
    """

    def __init__(
        self, names: list[str], depths: list[Tensor], K: list[Tensor], poses: list[Tensor]
    ):
        self.depths, self.K, self.poses = depths, K, poses
        sha = hashlib.sha1()
        for name, d, k, p in zip(names, depths, K, poses, strict=True):
            sha.update(name.encode())
            for t in (d, k, p):
                sha.update(t.detach().cpu().contiguous().numpy().tobytes())
        self.digest = sha.hexdigest()

    @classmethod
    def read(cls, scene: Scene, stride: int) -> _CloudFrames:
        """Frames 0, stride, 2·stride, ... of ``scene.frames``, without those whose pose is not
        finite (skipped with a warning).

        Raises:
            InputError: none of them has a finite pose.
        """
        chosen = range(0, len(scene.frames), stride)
        names, depths, K, poses, skipped = [], [], [], [], []
        for i in chosen:
            frame = scene.frames[i]
            if not bool(torch.isfinite(frame.cam_to_world).all()):
                skipped.append(frame.name)
                continue
            names.append(frame.name)
            depths.append(frame.depth.cpu())
            K.append(frame.K.cpu())
            poses.append(frame.cam_to_world.cpu())
        if skipped:
            log.warning(
                "scene %s: depth.source=release_cloud skips %d of the %d frames it fuses whose "
                "pose has inf/NaN: %s",
                scene.name,
                len(skipped),
                len(chosen),
                ", ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else ""),
            )
        if not names:
            raise InputError(
                f"scene {scene.name}: depth.source=release_cloud found no frame with a finite "
                f"pose among the {len(chosen)} it fuses (every {stride}th)"
            )
        return cls(names, depths, K, poses)

    def fuse(
        self, scan_points: Tensor, max_z: float, distance: float, depth_scale: float | None = None
    ) -> Tensor:
        """The dense cloud (D, 3) float64 on ``scan_points``' device; the frames are dropped."""
        dense = fuse_dense_cloud(
            self.depths,
            torch.stack(self.K),
            torch.stack(self.poses),
            scan_points,
            max_z=max_z,
            distance=distance,
            depth_scale=depth_scale,
        )
        self.depths, self.K, self.poses = [], [], []
        if dense.shape[0] == 0:
            log.warning("depth.source=release_cloud: the dense cloud is empty (no raw depth kept)")
        return dense


def same_cloud(a: Tensor | None, b: Tensor) -> bool:
    """Whether ``b`` is the cloud ``a`` (the same tensor, or a copy on another device)."""
    if a is None or a.shape != b.shape:
        return False
    if a is b:
        return True
    step = max(1, a.shape[0] // 64)
    return torch.equal(a[::step].cpu(), b[::step].cpu())
