"""Readers and writers of the files RGB-D loaders share: colour/depth images, pose txt, meshes, GT txt.

Every reader raises ``InputError`` naming the offending file; writers are atomic.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from ovmap.data.checks import check_pose
from ovmap.data.plyio import read_ply, write_ply
from ovmap.data.types import LazyImage
from ovmap.errors import InputError
from ovmap.utils.io import atomic_path, write_text_atomic


class MeshData(NamedTuple):
    """A mesh or cloud read from a PLY file.

    Attributes:
        points: (N, 3) float32 metres.
        colors: (N, 3) uint8 (grey 128 when the file has no colours).
        faces: (F, 3) int64, or None for a bare cloud.
    """

    points: Tensor
    colors: Tensor
    faces: Tensor | None


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically (``frame2`` before ``frame10``).

    Example:
        >>> sorted(["f10", "f2", "f1"], key=natural_key)
        ['f1', 'f2', 'f10']
    """
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _open(path: Path, what: str) -> Image.Image:
    if not path.is_file():
        raise InputError(f"{what} does not exist", path=path)
    try:
        return Image.open(path)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise InputError(f"cannot read {what}: {error}", path=path) from None


def image_size(path: str | Path, what: str = "image") -> tuple[int, int]:
    """(H, W) of an image file, read from its header without decoding the pixels."""
    path = Path(path)
    with _open(path, what) as img:
        w, h = img.size
    return int(h), int(w)


def read_color(path: str | Path) -> Tensor:
    """Reads a colour image (JPEG/PNG; grey or RGBA converted) as (H, W, 3) uint8."""
    path = Path(path)
    with _open(path, "colour image") as img:
        try:
            rgb = np.asarray(img.convert("RGB"))
        except OSError as error:
            raise InputError(f"cannot decode colour image: {error}", path=path) from None
    return torch.from_numpy(rgb.copy())


def lazy_color(path: str | Path) -> LazyImage:
    """A colour image whose size is read from its header now and whose pixels are decoded
    (``read_color``) only when a frame's ``rgb`` is first used.

    A missing or unreadable file is an error now; a file that is cut short or corrupt past its
    header is one when (and only if) something decodes it.
    """
    path = Path(path)
    return LazyImage(image_size(path, "colour image"), lambda: read_color(path), str(path))


class ZeroDepthWatch:
    """Names the depth folder when every depth image of a frame source is all zero.

    The pipelines skip a frame without valid depth (a sensor dropout) and fail only when all
    are skipped, naming the scene; a loader that sees every one of its ``n`` images come out
    all zero knows the folder (depth saved as 8-bit, a wrong export) and says so first.

    Args:
        folder: where the depth images are.
        n: how many frames the source has.
    """

    def __init__(self, folder: str | Path, n: int):
        self.folder, self.n = Path(folder), int(n)
        self._zero: set[int] = set()

    def saw(self, i: int, depth: np.ndarray | Tensor) -> None:
        """Notes frame ``i``'s depth (H, W).

        Raises:
            InputError: naming the folder once every frame's depth was all zero.
        """
        values = depth.numpy() if isinstance(depth, Tensor) else depth
        if values.any():
            return
        self._zero.add(i)  # one set per source; set.add is atomic under the GIL
        if len(self._zero) >= self.n:
            raise InputError(
                f"every one of the {self.n} depth images is all zero (0 = no depth): "
                "no frame can be lifted; check how the depth was exported",
                path=self.folder,
            )


def read_depth(path: str | Path, depth_scale: float) -> Tensor:
    """Reads a 16-bit single-channel depth PNG as (H, W) float32 metres = value / depth_scale.

    0 stays 0 (invalid).
    """
    path = Path(path)
    with _open(path, "depth image") as img:
        if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise InputError(
                f"depth image must be a 16-bit single-channel PNG; got PIL mode {img.mode}",
                path=path,
            )
        try:
            raw = np.asarray(img)
        except (OSError, SyntaxError, ValueError) as error:
            raise InputError(f"cannot decode depth image: {error}", path=path) from None
    depth = np.divide(raw, np.float32(depth_scale), dtype=np.float32)  # one pass, no temporary
    return torch.from_numpy(depth)


def write_color(path: str | Path, rgb: Tensor | np.ndarray, quality: int = 95) -> None:
    """Writes (H, W, 3) uint8 as JPEG (by suffix) or PNG, atomically."""
    arr = np.asarray(rgb.cpu() if isinstance(rgb, Tensor) else rgb, dtype=np.uint8)
    with atomic_path(path) as tmp:
        if Path(path).suffix.lower() in (".jpg", ".jpeg"):
            Image.fromarray(arr).save(tmp, format="JPEG", quality=quality)
        else:
            Image.fromarray(arr).save(tmp, format="PNG")


def write_depth(path: str | Path, depth: Tensor | np.ndarray, depth_scale: float) -> None:
    """Writes (H, W) metres as a 16-bit PNG of round(depth * depth_scale), atomically."""
    arr = np.asarray(depth.cpu() if isinstance(depth, Tensor) else depth, dtype=np.float64)
    raw = np.rint(arr * depth_scale)
    if raw.max(initial=0) > 65535:
        raise InputError(
            f"depth up to {arr.max():.2f} m does not fit 16 bits at depth_scale {depth_scale}",
            path=path,
        )
    with atomic_path(path) as tmp:
        Image.fromarray(raw.astype(np.uint16)).save(tmp, format="PNG")


def _numbers(line: str, path: Path, lineno: int) -> np.ndarray:
    try:
        return np.array(line.split(), dtype=np.float64)
    except ValueError:
        raise InputError(
            f"line {lineno} holds a non-number: {line.strip()[:80]!r}", path=path
        ) from None


def _check_pose(pose: np.ndarray, path: Path, where: str) -> np.ndarray:
    if not np.isfinite(pose).all():
        raise InputError(f"{where}: pose holds non-finite values (an invalid pose)", path=path)
    check_pose(pose, path, where)
    return pose


def read_pose_txt(path: str | Path) -> Tensor:
    """Reads a 4×4 camera-to-world matrix (16 numbers, row-major, any line breaks) as float32."""
    path = Path(path)
    if not path.is_file():
        raise InputError("pose file does not exist", path=path)
    values = _numbers(path.read_text(), path, 1)
    if values.size != 16:
        raise InputError(f"pose file must hold 16 numbers (4×4); got {values.size}", path=path)
    pose = _check_pose(values.reshape(4, 4), path, "pose")
    return torch.from_numpy(pose.astype(np.float32))


def read_traj_txt(path: str | Path) -> Tensor:
    """Reads a trajectory file, one 4×4 camera-to-world per line (16 numbers, row-major).

    Returns:
        (T, 4, 4) float32; blank lines are skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file does not exist", path=path)
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        values = _numbers(line, path, lineno)
        if values.size != 16:
            raise InputError(
                f"line {lineno} must hold 16 numbers (a row-major 4×4 pose); got {values.size}",
                path=path,
            )
        poses.append(_check_pose(values.reshape(4, 4), path, f"line {lineno}"))
    if not poses:
        raise InputError("trajectory file has no poses", path=path)
    return torch.from_numpy(np.stack(poses).astype(np.float32))


def write_traj_txt(path: str | Path, poses: Tensor) -> None:
    """Writes (T, 4, 4) poses one per line, 16 numbers row-major, exact for float32."""
    rows = poses.detach().cpu().to(torch.float64).reshape(-1, 16).tolist()
    write_text_atomic(path, "".join(" ".join(repr(v) for v in r) + "\n" for r in rows))


def write_pose_txt(path: str | Path, pose: Tensor) -> None:
    """Writes one 4×4 pose as 4 lines of 4 numbers, exact for float32."""
    rows = pose.detach().cpu().to(torch.float64).tolist()
    write_text_atomic(path, "".join(" ".join(repr(v) for v in r) + "\n" for r in rows))


def read_mesh(path: str | Path) -> MeshData:
    """Reads a PLY mesh (or a cloud: a PLY without faces), keeping vertex order.

    Uses the project's one PLY reader (``ovmap.data.plyio``), whose errors name the file;
    a file without colours gets mid-grey vertices.
    """
    ply = read_ply(path)
    n = ply.points.shape[0]
    rgb = ply.colors if ply.colors is not None else torch.full((n, 3), 128, dtype=torch.uint8)
    return MeshData(ply.points, rgb, ply.faces)


def write_mesh(
    path: str | Path, points: Tensor, colors: Tensor, faces: Tensor | None = None
) -> None:
    """Writes a binary PLY mesh (or cloud when ``faces`` is None) with uint8 colours, atomically."""
    write_ply(path, points, colors, faces)


def read_gt_txt(path: str | Path, num_vertices: int) -> Tensor:
    """Reads a GT txt (one ``label_id * 1000 + instance`` per vertex) as (N,) int64.

    Raises:
        InputError: naming the file when it is missing, holds a non-integer or a negative id,
            or its length differs from ``num_vertices``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("GT file does not exist", path=path)
    try:
        ids = np.array(path.read_bytes().split(), dtype=np.int64)
    except (ValueError, OverflowError):
        raise InputError("GT file must hold one integer per line", path=path) from None
    if ids.shape[0] != num_vertices:
        raise InputError(
            f"GT file has {ids.shape[0]} ids but the mesh has {num_vertices} vertices", path=path
        )
    if (ids < 0).any():
        raise InputError("GT ids must be >= 0 (0 = unannotated)", path=path)
    return torch.from_numpy(ids)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> Tensor:
    """(3, 3) float32 pinhole K.

    Example:
        >>> intrinsics_matrix(600.0, 600.0, 599.5, 339.5)[0].tolist()
        [600.0, 0.0, 599.5]
    """
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)


def scale_intrinsics(K: Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> Tensor:
    """K of an image of size ``from_hw`` (H, W) resized to ``to_hw``; pixel centres at integers.

    ``f' = f · s`` and ``c' = (c + 0.5) · s − 0.5`` per axis, ``s`` = new / old size.

    Example:
        >>> K = intrinsics_matrix(100.0, 100.0, 31.5, 23.5)
        >>> scale_intrinsics(K, (48, 64), (96, 128))[0].tolist()
        [200.0, 0.0, 63.5]
    """
    sy = to_hw[0] / from_hw[0]
    sx = to_hw[1] / from_hw[1]
    out = K.clone().to(torch.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out.to(torch.float32)
