"""Geometry checks every loader runs before a camera is used: a wrong K or pose gives a
plausible-looking wrong map, so each failure is an error naming the file and the numbers.

- Intrinsics: fx and fy finite and > 0, the last row ``0 0 1``, and the principal point inside
  the image it belongs to, within ``PRINCIPAL_POINT_MAX_OFFSET`` of the image size from the
  centre. Intrinsics of a 640×480 camera read against 320×240 images put the principal point at
  the image's corner: that is the check that catches depth images of another resolution when no
  file declares their size.
- Image sizes: against a size a file declares (ScanNet's ``<scene>.txt`` ``depthWidth`` …,
  ``intrinsics.json`` ``width``/``height``) and against the scene's first frame.
- Poses: camera-to-world must be rigid: ``RᵀR = I`` within ``ROTATION_TOL``, ``det R = +1``
  (not mirrored) and the last row ``0 0 0 1``. Non-finite poses are the loader's business
  (ScanNet: untracked frames, skipped with one warning).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.utils.params import DepthScale, check

ROTATION_TOL = 1e-3
"""Largest |RᵀR − I| entry accepted for a pose's rotation (ScanNet's text poses reach ~1e-6)."""

LAST_ROW_TOL = 1e-6
"""Largest |last row − (0, 0, 0, 1)| entry accepted for a 4×4 pose."""

PRINCIPAL_POINT_MAX_OFFSET = 0.25
"""Largest distance of the principal point from the image centre, as a fraction of the image's
width (for cx) or height (for cy). Real cameras sit within a few percent of the centre."""


def check_depth_scale(depth_scale: object) -> float:
    """The ``dataset.depth_scale`` setting (depth PNG units per metre) as a float.

    Raises:
        InputError: naming ``dataset.depth_scale`` unless it is a finite number > 0 (NaN would
            make every depth NaN, so every frame invalid, and blame the depth images).

    Example:
        >>> check_depth_scale(1000)
        1000.0
    """
    return float(check("dataset.depth_scale", DepthScale, depth_scale))


def _as_numpy(m: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(m, Tensor):
        return m.detach().cpu().to(torch.float64).numpy()
    return np.asarray(m, dtype=np.float64)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def check_intrinsics(
    K: Tensor | np.ndarray,
    size: tuple[int, int] | None,
    path: str | Path | None,
    what: str = "intrinsics",
) -> None:
    """Checks a (3, 3) pinhole K, and its principal point against the (H, W) image it serves.

    Args:
        K: (3, 3) intrinsics, pixel units, pixel centres at integers.
        size: (H, W) of the images ``K`` belongs to; None = only the focal lengths are checked.
        path: the file ``K`` was read from, named in the message.
        what: what ``K`` is, for the message (``"depth intrinsics"``).

    Raises:
        InputError: naming ``path``, for a non-finite K, fx or fy <= 0, a last row other than
            ``0 0 1``, or a principal point outside the image or far from its centre.

    Example:
        >>> K = torch.tensor([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
        >>> check_intrinsics(K, (480, 640), "K.txt")
        >>> check_intrinsics(K, (240, 320), "K.txt")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ovmap.errors.InputError: K.txt: principal point (319.5, 239.5) of the intrinsics is ...
    """
    k = _as_numpy(K)
    if k.shape != (3, 3):
        raise InputError(f"{what} must be 3×3; got shape {k.shape}", path=path)
    if not np.isfinite(k).all():
        raise InputError(f"{what} must be finite; got {k.tolist()}", path=path)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(
            f"{what}: focal lengths must be > 0; got fx = {_fmt(fx)}, fy = {_fmt(fy)}", path=path
        )
    if not np.allclose(k[2], [0.0, 0.0, 1.0], atol=1e-6) or abs(k[1, 0]) > 1e-6:
        raise InputError(
            f"{what}: a pinhole K is [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; got {k.tolist()}",
            path=path,
        )
    if size is None:
        return
    h, w = int(size[0]), int(size[1])
    inside = -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5
    centred = (
        abs(cx - (w - 1) / 2) <= PRINCIPAL_POINT_MAX_OFFSET * w
        and abs(cy - (h - 1) / 2) <= PRINCIPAL_POINT_MAX_OFFSET * h
    )
    if not (inside and centred):
        where = "outside" if not inside else "far from the centre of"
        raise InputError(
            f"principal point ({_fmt(cx)}, {_fmt(cy)}) of the {what} is {where} the {w}×{h} "
            f"(W×H) image it belongs to (allowed: within {PRINCIPAL_POINT_MAX_OFFSET:g} of the "
            "size from the centre): the intrinsics are of another resolution, or the images are",
            path=path,
        )


def check_image_size(
    got: tuple[int, int], want: tuple[int, int], path: str | Path, what: str, source: str
) -> None:
    """Checks an image's (H, W) against the size ``source`` declares for it.

    Raises:
        InputError: naming ``path`` with both sizes (W×H).

    Example:
        >>> check_image_size((480, 640), (480, 640), "d/0.png", "depth image", "scene.txt")
    """
    if tuple(got) != tuple(want):
        raise InputError(
            f"{what} is {got[1]}×{got[0]} (W×H) but {source} says {want[1]}×{want[0]}",
            path=path,
        )


def check_frame_size(
    got: tuple[int, ...], want: tuple[int, int] | None, path: str | Path, what: str, first: str
) -> None:
    """Checks one frame's image (H, W) against the scene's first frame's (None = unchecked).

    Raises:
        InputError: naming ``path``, both sizes (W×H) and the first frame.

    Example:
        >>> check_frame_size((480, 640), (480, 640), "depth/7.png", "depth", "0")
    """
    if want is not None and tuple(got) != tuple(want):
        raise InputError(
            f"{what} image is {got[1]}×{got[0]} (W×H) but the scene's first {what} image "
            f"({first}) is {want[1]}×{want[0]}; every frame must share one size",
            path=path,
        )


def pose_problem(pose: Tensor | np.ndarray) -> str | None:
    """Why a finite (4, 4) camera-to-world is not rigid, or None when it is.

    Example:
        >>> pose_problem(np.eye(4)) is None
        True
        >>> pose_problem(np.diag([2.0, 2.0, 2.0, 1.0]))
        'rotation is not orthonormal: |RᵀR − I| reaches 3 (tolerance 0.001), a scaled or sheared matrix'
    """
    p = _as_numpy(pose)
    if p.shape != (4, 4):
        return f"a pose must be 4×4; got shape {p.shape}"
    if not np.isfinite(p).all():
        return "pose holds inf/NaN"
    row = p[3]
    if np.abs(row - [0.0, 0.0, 0.0, 1.0]).max() > LAST_ROW_TOL:
        return f"last row must be 0 0 0 1; got {' '.join(_fmt(v) for v in row)}"
    r = p[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > ROTATION_TOL:
        return (
            f"rotation is not orthonormal: |RᵀR − I| reaches {_fmt(err)} (tolerance "
            f"{ROTATION_TOL:g}), a scaled or sheared matrix"
        )
    det = float(np.linalg.det(r))
    if det < 0:
        return f"det(R) = {_fmt(det)}: a mirrored (left-handed) rotation, not a camera pose"
    return None


def check_pose(pose: Tensor | np.ndarray, path: str | Path | None, where: str = "") -> None:
    """Raises ``InputError`` naming ``path`` when ``pose`` is not a rigid camera-to-world.

    Args:
        pose: (4, 4) camera-to-world.
        path: its file.
        where: a location inside the file (``"line 12"``), or "".
    """
    problem = pose_problem(pose)
    if problem is not None:
        prefix = f"{where}: " if where else ""
        raise InputError(f"{prefix}pose is not a rigid camera-to-world: {problem}", path=path)


def check_cameras(frames, where: str) -> None:
    """Checks every frame's camera of a frame source (any dataset, also ones built in code):
    finite rigid poses and finite positive focal lengths.

    Args:
        frames: a ``FrameSource`` (its ``poses()`` and ``intrinsics()``, no image decoded).
        where: the scene, for messages (``"scene scene0000_00"``).

    Raises:
        InputError: naming the first bad frame (its index in the source) and why.
    """
    poses = frames.poses().detach().cpu().to(torch.float64)  # (T, 4, 4)
    for t in range(poses.shape[0]):
        problem = pose_problem(poses[t])
        if problem is not None:
            raise InputError(f"{where}: frame {t}: pose is not a rigid camera-to-world: {problem}")
    Ks = frames.intrinsics().detach().cpu().to(torch.float64)  # (T, 3, 3)
    for t in range(Ks.shape[0]):
        check_intrinsics(Ks[t], None, None, f"{where}: frame {t}: intrinsics")
