"""The depth stage: which depth the lift uses per frame batch (raw, synthetic or supplemented)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from ovmap.data.types import Frame, Scene
from ovmap.errors import InputError
from ovmap.ops.depth import (
    SUPPLEMENT_RULES,
    estimate_point_spacing,
    render_synthetic_depth,
    supplement_depth,
)
from ovmap.ops.geometry import vertex_normals
from ovmap.ops.render import BACKENDS

MODES = ("raw", "synthetic", "supplemented")


class DepthStage:
    """Gives the lift its depth: the sensor's I_d, the cloud's I_d' or I_sd (paper eq. 1).

    Synthetic depth is splatted from the scene cloud at each frame's depth resolution, with its
    depth intrinsics ``frame.K`` and pose (``render_synthetic_depth``). It needs the cloud's
    point spacing and, for tangent-plane depth, normals: ``prepare(scene)`` (called once per
    scene by the pipeline) estimates the spacing when ``spacing`` is None and takes vertex
    normals from the mesh faces; both are cached for that scene's points (also when they come
    back moved to another device). A call with points ``prepare`` has not seen estimates the
    spacing from the bare cloud then and there (no normals: flat splats).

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

    Example:
        >>> stage = DepthStage("raw")
        >>> f = Frame(torch.zeros(2, 2, 3, dtype=torch.uint8), torch.ones(2, 2), torch.eye(3), torch.eye(4), 0)
        >>> stage(torch.zeros(1, 3), [f, f]).shape
        torch.Size([2, 2, 2])
    """

    def __init__(
        self,
        mode: str = "supplemented",
        spacing: float | None = None,
        splat_scale: float = 1.0,
        close: bool = True,
        use_normals: bool = True,
        max_radius_px: int = 64,
        cache_dir: str | None = None,
        rule: str = "paper",
        backend: str = "auto",
    ):
        if mode not in MODES:
            raise InputError(f"unknown depth mode {mode!r}; valid modes: {', '.join(MODES)}")
        if spacing is not None and not spacing > 0:
            raise InputError(f"depth.spacing must be > 0 metres or None; got {spacing}")
        if not splat_scale > 0:
            raise InputError(f"depth.splat_scale must be > 0; got {splat_scale}")
        if rule not in SUPPLEMENT_RULES:
            raise InputError(
                f"unknown depth.rule {rule!r}; valid rules: {', '.join(SUPPLEMENT_RULES)}"
            )
        if int(max_radius_px) < 1:
            raise InputError(f"depth.max_radius_px must be >= 1; got {max_radius_px}")
        if backend not in BACKENDS:
            raise InputError(f"unknown depth.backend {backend!r}; valid: {', '.join(BACKENDS)}")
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

    def prepare(self, scene: Scene) -> None:
        """Estimates and caches the spacing (when not given) and normals of ``scene``'s cloud."""
        if self.mode == "raw":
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
        its spacing. ``depth.spacing``, when set, still takes precedence."""
        if self.mode == "raw":
            return
        self._points = points
        self._spacing = float(self.spacing) if self.spacing is not None else float(spacing)
        self._normals = normals if self.use_normals else None

    def cache_key(self) -> str:
        """What the synthetic depth of the prepared cloud depends on besides the cloud and the
        cameras: the spacing, the splat settings, whether normals are used (after ``prepare``)
        and, on the CPU, the splat's implementation. Not the mode or the rule: those are
        applied to the synthetic depth."""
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
        return repr(key)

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
        """The synthetic depth I_d' of a batch of frames, splatted from ``points``.

        Args:
            points: (N, 3) scene cloud P, metres.
            frames: B frames sharing one depth size (H, W) (``depth_size``).

        Returns:
            (B, H, W) metres, 0 = no point, on ``points``' device.
        """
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


def same_cloud(a: Tensor | None, b: Tensor) -> bool:
    """Whether ``b`` is the cloud ``a`` (the same tensor, or a copy on another device)."""
    if a is None or a.shape != b.shape:
        return False
    if a is b:
        return True
    step = max(1, a.shape[0] // 64)
    return torch.equal(a[::step].cpu(), b[::step].cpu())
