"""TSDF fusion: posed RGB-D frames → one coloured triangle mesh (open3d's TSDF volumes, CPU).

``fuse_tsdf`` uses the legacy ``ScalableTSDFVolume`` (with a dense fallback); ``fuse_tsdf_blocks``
uses the tensor ``VoxelBlockGrid`` (sparse 8³ blocks, an observation threshold, vertices in a
canonical order so the mesh does not depend on the hash map's thread schedule).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Annotated, NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.stdsort import float_order_key, stable_argsort_u32
from ovmap.utils.params import Metres, NonNegative, Range, checked

log = logging.getLogger(__name__)

_MAX_UNIFORM_RES = 512


class RGBDFrame(Protocol):
    """What fusion reads of one frame (``ovmap.data.Frame`` is one).

    Attributes:
        rgb: (Hc, Wc, 3) uint8 colour.
        depth: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) depth intrinsics.
        rgb_K: (3, 3) colour intrinsics when colour has another size than depth, else None.
        cam_to_world: (4, 4) camera-to-world, OpenCV camera axes.
    """

    rgb: Tensor
    depth: Tensor
    K: Tensor
    rgb_K: Tensor | None
    cam_to_world: Tensor


class FusedMesh(NamedTuple):
    """The mesh extracted from a TSDF volume.

    Attributes:
        points: (N, 3) float32 vertices, metres.
        colors: (N, 3) uint8 vertex colours.
        faces: (F, 3) int64 triangles.
    """

    points: Tensor
    colors: Tensor
    faces: Tensor


def fuse_tsdf(
    frames: Sequence[RGBDFrame], voxel: float, trunc: float, max_depth: float
) -> FusedMesh:
    """Fuses frames into a triangle mesh with open3d's ``ScalableTSDFVolume`` (CPU).

    Colour of a different size is sampled at each depth pixel through ``rgb_K · K⁻¹`` (colour and
    depth share the optical centre), so any pair of intrinsics works.

    Args:
        frames: T posed RGB-D frames, read one at a time (a lazy ``FrameSource`` works); they are
            read a second time when the fallback below runs.
        voxel: voxel size in metres; trunc: SDF truncation in metres; max_depth: depth beyond
            this (metres) is ignored.

    Returns:
        The extracted mesh: points (N, 3) float32, colors (N, 3) uint8, faces (F, 3) int64.

    Raises:
        InputError: the volume holds no surface (no valid depth, or wrong poses / scale).
    """
    import open3d as o3d

    integration = o3d.pipelines.integration
    volume = integration.ScalableTSDFVolume(
        voxel_length=float(voxel),
        sdf_trunc=float(trunc),
        color_type=integration.TSDFVolumeColorType.RGB8,
    )
    lo, hi = _integrate(volume, frames, max_depth)
    mesh = volume.extract_triangle_mesh()
    if len(mesh.vertices) == 0 and np.isfinite(lo).all():
        # Some open3d 0.20 CPU builds integrate nothing into the hashed (scalable) volume; a dense
        # cube over the observed points gives the same surface at bounded memory.
        length = float((hi - lo).max()) + 4.0 * trunc
        resolution = min(_MAX_UNIFORM_RES, int(np.ceil(length / voxel)))
        log.info(
            "scalable TSDF came back empty; fusing again in a %d³ uniform volume (%.3f m voxels)",
            resolution,
            length / resolution,
        )
        volume = integration.UniformTSDFVolume(
            length=length,
            resolution=resolution,
            sdf_trunc=float(trunc),
            color_type=integration.TSDFVolumeColorType.RGB8,
            origin=(lo - 2.0 * trunc).reshape(3, 1),
        )
        _integrate(volume, frames, max_depth)
        mesh = volume.extract_triangle_mesh()
    points = np.asarray(mesh.vertices)
    if points.shape[0] == 0:
        raise InputError(
            "TSDF fusion produced no surface: check depth_scale, max_depth and the poses"
        )
    colors = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    faces = np.asarray(mesh.triangles).astype(np.int64)
    return FusedMesh(
        torch.from_numpy(points.astype(np.float32)),
        torch.from_numpy(colors),
        torch.from_numpy(faces),
    )


def _integrate(
    volume, frames: Sequence[RGBDFrame], max_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    """Integrates every frame into an open3d TSDF volume; returns the (3,) world bounds seen."""
    import open3d as o3d

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in range(len(frames)):
        f = frames[i]
        h, w = int(f.depth.shape[0]), int(f.depth.shape[1])
        K = f.K.to(torch.float64)
        rgb = f.rgb.numpy()
        if f.rgb_K is not None:
            rgb = _color_at_depth_pixels(rgb, f.rgb_K.to(torch.float64) @ torch.linalg.inv(K), h, w)
        depth = np.ascontiguousarray(f.depth.numpy(), dtype=np.float32)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(depth),
            depth_scale=1.0,
            depth_trunc=float(max_depth),
            convert_rgb_to_intensity=False,
        )
        intr = o3d.camera.PinholeCameraIntrinsic(
            w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        )
        cam_to_world = f.cam_to_world.to(torch.float64).numpy()
        volume.integrate(rgbd, intr, np.linalg.inv(cam_to_world))
        v, u = np.nonzero((depth > 0) & (depth <= max_depth))
        if v.size:
            z = depth[v, u].astype(np.float64)
            x = (u - float(K[0, 2])) / float(K[0, 0]) * z
            y = (v - float(K[1, 2])) / float(K[1, 1]) * z
            world = np.stack([x, y, z], 1) @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
            lo, hi = np.minimum(lo, world.min(0)), np.maximum(hi, world.max(0))
    return lo, hi


def _color_at_depth_pixels(rgb: np.ndarray, H: Tensor, h: int, w: int) -> np.ndarray:
    """(h, w, 3) colour sampled (nearest) at the depth pixels mapped by homography ``H`` (3, 3);
    pixels that map outside the (Hc, Wc, 3) ``rgb`` are black."""
    v, u = np.meshgrid(
        np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij"
    )
    pix = np.stack([u, v, np.ones_like(u)], -1) @ H.numpy().T  # (h, w, 3)
    uc = np.rint(pix[..., 0] / pix[..., 2]).astype(np.int64)
    vc = np.rint(pix[..., 1] / pix[..., 2]).astype(np.int64)
    hc, wc = rgb.shape[:2]
    inside = (uc >= 0) & (uc < wc) & (vc >= 0) & (vc < hc)
    out = np.zeros((h, w, 3), np.uint8)
    out[inside] = rgb[vc[inside], uc[inside]]
    return out


_BLOCK_RESOLUTION = 8


def fuse_tsdf_blocks(
    frames: Sequence[RGBDFrame],
    voxel: float,
    trunc: float,
    max_depth: float,
    min_weight: float = 0.5,
    block_count: int = 4096,
) -> FusedMesh:
    """Fuses frames into a triangle mesh with open3d's sparse ``VoxelBlockGrid`` (CPU): a
    ``TSDFMesh`` of every pixel, each frame integrated in order, then extracted once.

    Each frame updates the voxels within ``trunc`` of its depth (running weighted mean of the
    truncated SDF and of the colour, weight 1 per observation); marching cubes then extracts the
    zero crossing where the weight exceeds ``min_weight``. Vertices at one position are welded
    (open3d repeats a vertex per block that touches its edge) and come back sorted by
    (x, y, z), each face rotated to start at its smallest vertex (orientation kept) and faces
    sorted, so equal inputs give equal arrays whatever order the hash map's threads left.

    Args:
        frames: T posed RGB-D frames, read once each, in order (a lazy ``FrameSource`` works);
            colour of another size than depth is projected through its own intrinsics.
        voxel: voxel size in metres; trunc: SDF truncation in metres (>= voxel); max_depth:
            depth beyond this (metres) is ignored.
        min_weight: observations a voxel needs (exclusive) before it carries surface.
        block_count: initial capacity of the block hash map (it grows when full).

    Returns:
        The extracted mesh: points (N, 3) float32, colors (N, 3) uint8, faces (F, 3) int64.

    Raises:
        InputError: bad sizes, or the volume holds no surface (no valid depth, wrong poses).

    Example:
        >>> from types import SimpleNamespace as Frame
        >>> K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
        >>> wall = Frame(rgb=torch.full((12, 16, 3), 90, dtype=torch.uint8),
        ...              depth=torch.full((12, 16), 1.0), K=K, rgb_K=None, cam_to_world=torch.eye(4))
        >>> mesh = fuse_tsdf_blocks([wall], voxel=0.02, trunc=0.06, max_depth=3.0)
        >>> bool((mesh.points[:, 2] - 1.0).abs().max() < 0.02)
        True
    """
    volume = TSDFMesh(voxel, trunc, max_depth, 1, min_weight, block_count)
    for i in range(len(frames)):
        f = frames[i]
        volume.integrate(f.depth, f.K, f.cam_to_world, f.rgb, f.rgb_K)
    return volume.extract()


class TSDFMesh:
    """A coloured triangle mesh that grows with posed RGB-D frames: open3d's sparse
    ``VoxelBlockGrid`` TSDF (CPU), each frame integrated as it comes, the mesh extracted on
    demand (``extract``, in the canonical order of ``fuse_tsdf_blocks``).

    Live mapping without a prior (``ovmap.live``, ``live.mesh``) segments this mesh with the
    offline Segmentator at each snapshot, so its superpoints see faces and the normals of the
    fused surface, as a scan's mesh gives them, instead of a kNN graph of the grown cloud.

    Args:
        voxel: TSDF voxel edge in metres (2 cm ≈ ScanNet's vertex spacing).
        trunc: SDF truncation in metres (>= voxel; 3 voxels keep every surface seen above
            19.5°, ``ovmap.synthetic.reconstruct.TRUNCATION``).
        max_depth: depth beyond this (metres) is ignored.
        stride: every ``stride``-th depth row and column is integrated (the intrinsics scaled
            to match; colour stays at its own size); 1 = every pixel.
        min_weight: observations a voxel needs (exclusive) before it carries surface.
        block_count: initial capacity of the block hash map (it doubles when full; each
            8³-voxel block holds 10 KiB).

    Raises:
        InputError: bad sizes.

    Example:
        >>> K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
        >>> volume = TSDFMesh(voxel=0.02, trunc=0.06, max_depth=3.0, stride=1)
        >>> volume.integrate(torch.full((12, 16), 1.0), K, torch.eye(4))
        >>> mesh = volume.extract()
        >>> bool((mesh.points[:, 2] - 1.0).abs().max() < 0.02), volume.num_frames
        (True, 1)
    """

    @checked("tsdf")  # live.mesh, or a dataset's own TSDF (dataset.tsdf_*)
    def __init__(
        self,
        voxel: Metres = 0.02,
        trunc: Metres = 0.06,
        max_depth: Metres = 4.0,
        stride: Annotated[int, Range(ge=1)] = 1,
        min_weight: NonNegative = 0.5,
        block_count: Annotated[int, Range(ge=1)] = 4096,
    ):
        if not float(voxel) <= float(trunc):
            raise InputError(f"the TSDF's voxel must be <= its trunc; got {voxel} > {trunc}")
        import open3d as o3d

        self.voxel, self.trunc, self.max_depth = float(voxel), float(trunc), float(max_depth)
        self.stride, self.min_weight = stride, float(min_weight)
        self.num_frames = 0  # frames that touched the volume
        core = o3d.core
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(core.float32, core.float32, core.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel,
            block_resolution=_BLOCK_RESOLUTION,
            block_count=int(block_count),
            device=core.Device("CPU:0"),
        )

    @property
    def num_blocks(self) -> int:
        """8³-voxel blocks allocated so far."""
        return int(self._grid.hashmap().size())

    def nbytes(self) -> int:
        """Bytes held by the allocated blocks (tsdf, weight and colour: 5 float32 a voxel)."""
        return self.num_blocks * _BLOCK_RESOLUTION**3 * 5 * 4

    def integrate(
        self,
        depth: Tensor,
        K: Tensor,
        cam_to_world: Tensor,
        rgb: Tensor | None = None,
        rgb_K: Tensor | None = None,
    ) -> None:
        """Integrates one frame (a frame without valid depth within ``max_depth`` is skipped:
        open3d refuses a frame that touches no block).

        Args:
            depth: (H, W) metres, 0 = invalid.
            K: (3, 3) intrinsics of ``depth``.
            cam_to_world: (4, 4) camera-to-world pose, OpenCV axes.
            rgb: (Hc, Wc, 3) uint8 colour; None = grey.
            rgb_K: (3, 3) intrinsics of ``rgb``; None = ``K`` (same grid).
        """
        import open3d as o3d

        core = o3d.core
        depth = depth.cpu()
        if depth.ndim != 2 or K.shape != (3, 3) or cam_to_world.shape != (4, 4):
            raise InputError(
                f"TSDFMesh.integrate needs depth (H, W), K (3, 3) and a (4, 4) pose; got "
                f"{tuple(depth.shape)}, {tuple(K.shape)}, {tuple(cam_to_world.shape)}"
            )
        d = depth[:: self.stride, :: self.stride] if self.stride > 1 else depth
        if not bool(((d > 0) & (d <= self.max_depth)).any()):
            return
        Kd = K.to(torch.float64).cpu()
        Kc = Kd if rgb_K is None else rgb_K.to(torch.float64).cpu()
        if self.stride > 1:  # pixel s·u' of the full grid is pixel u' of the strided one
            Kd = Kd.clone()
            Kd[:2] /= self.stride
        if rgb is None:
            rgb = torch.full((*depth.shape, 3), 128, dtype=torch.uint8)
            Kc = K.to(torch.float64).cpu()
        depth_K, color_K = core.Tensor(Kd.numpy()), core.Tensor(Kc.numpy())
        extrinsic = core.Tensor(np.linalg.inv(cam_to_world.to(torch.float64).cpu().numpy()))
        depth_img = o3d.t.geometry.Image(
            core.Tensor(np.ascontiguousarray(d.numpy(), dtype=np.float32))
        )
        color = o3d.t.geometry.Image(
            core.Tensor(np.ascontiguousarray(rgb.cpu().numpy(), dtype=np.float32))
        )
        multiplier = self.trunc / self.voxel  # open3d states the truncation in voxels
        blocks = self._grid.compute_unique_block_coordinates(
            depth_img, depth_K, extrinsic, 1.0, self.max_depth, multiplier
        )
        self._grid.integrate(
            blocks,
            depth_img,
            color,
            depth_K,
            color_K,
            extrinsic,
            1.0,
            self.max_depth,
            multiplier,
        )
        self.num_frames += 1

    def extract(self) -> FusedMesh:
        """The mesh of what was integrated so far (marching cubes where the weight exceeds
        ``min_weight``), welded and in canonical order.

        Raises:
            InputError: the volume holds no surface yet (no valid depth, wrong poses).
        """
        if self.num_blocks == 0:
            raise InputError(
                "TSDF fusion produced no surface: check depth_scale, max_depth and the poses"
            )
        mesh = self._grid.extract_triangle_mesh(weight_threshold=self.min_weight)
        if "positions" not in mesh.vertex or mesh.vertex.positions.shape[0] == 0:
            raise InputError(
                "TSDF fusion produced no surface: check depth_scale, max_depth and the poses"
            )
        points = mesh.vertex.positions.numpy().astype(np.float32)
        colors = mesh.vertex.colors.numpy().astype(np.float64)
        faces = mesh.triangle.indices.numpy().astype(np.int64)
        return FusedMesh(*_canonical_order(points, colors, faces))


def _canonical_order(
    points: np.ndarray, colors: np.ndarray, faces: np.ndarray
) -> tuple[Tensor, Tensor, Tensor]:
    """The mesh welded and in a canonical order: vertices at one position merged (open3d emits
    a vertex once per block that touches its edge, in thread order; the colour is their mean),
    sorted by (x, y, z); faces rotated to start at their smallest vertex (orientation kept),
    degenerate and repeated ones dropped, sorted; vertices no face uses dropped.

    Args:
        points: (N, 3) float32; colors: (N, 3) float colours 0..255; faces: (F, 3) int64.
    """
    order = _lexsort_rows(points)  # (N,) by x, then y, then z
    ordered = points[order]
    starts = np.ones(points.shape[0], bool)
    starts[1:] = (ordered[1:] != ordered[:-1]).any(1)  # a new position begins a vertex
    unique = ordered[starts]  # (U, 3)
    inverse = np.empty(points.shape[0], np.int64)
    inverse[order] = np.cumsum(starts) - 1  # (N,) welded vertex of each input vertex
    count = np.bincount(inverse, minlength=unique.shape[0]).astype(np.float64)  # (U,)
    mean = (
        np.stack([np.bincount(inverse, colors[:, c], unique.shape[0]) for c in range(3)], 1)
        / np.maximum(count, 1)[:, None]
    )  # (U, 3)
    faces = inverse[faces]  # (F, 3)
    faces = faces[
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    ]
    first = np.argmin(faces, 1)[:, None]
    faces = np.take_along_axis(faces, (first + np.arange(3)) % 3, 1)  # rotation keeps orientation
    faces = _unique_rows(faces)  # (F', 3) sorted rows, repeats dropped
    used = np.zeros(unique.shape[0], bool)
    used[faces.reshape(-1)] = True
    rank = np.cumsum(used) - 1  # order kept
    return (
        torch.from_numpy(np.ascontiguousarray(unique[used], dtype=np.float32)),
        torch.from_numpy(np.clip(np.rint(mean[used]), 0, 255).astype(np.uint8)),
        torch.from_numpy(np.ascontiguousarray(rank[faces], dtype=np.int64)),
    )


_KEY_BITS = 21


def _unique_rows(rows: np.ndarray) -> np.ndarray:
    """The distinct rows of (F, 3) non-negative integer ``rows``, sorted by column 0, then 1,
    then 2. Below 2²¹ a row is its own 63-bit key, so an unstable sort of the keys (numpy's
    vectorised one; 5× faster than the stable argsort) gives the rows back decoded.

    Example:
        >>> _unique_rows(np.array([[2, 0, 1], [0, 5, 3], [2, 0, 1]])).tolist()
        [[0, 5, 3], [2, 0, 1]]
    """
    if rows.size and rows.min() >= 0 and rows.max() < 1 << _KEY_BITS:
        r = rows.astype(np.int64)
        key = (r[:, 0] << (2 * _KEY_BITS)) | (r[:, 1] << _KEY_BITS) | r[:, 2]
        key.sort()
        key = key[np.concatenate([[True], key[1:] != key[:-1]])]
        mask = (1 << _KEY_BITS) - 1
        return np.stack([key >> (2 * _KEY_BITS), (key >> _KEY_BITS) & mask, key & mask], 1)
    rows = rows[_lexsort_rows(rows)]
    repeat = np.zeros(rows.shape[0], bool)
    repeat[1:] = (rows[1:] == rows[:-1]).all(1)
    return rows[~repeat]


def _lexsort_rows(rows: np.ndarray) -> np.ndarray:
    """(N,) the order of the (N, 3) rows by column 0, then 1, then 2, ties in input order:
    ``np.lexsort`` of the columns, as one stable argsort of a 63-bit key of the columns' ranks
    (3× faster on a room's mesh) when each column has fewer than 2²¹ distinct values.

    Example:
        >>> r = np.array([[1.0, 2, 0], [0.5, 9, 9], [1.0, 1, 5], [1.0, 2, 0]], np.float32)
        >>> _lexsort_rows(r).tolist()
        [1, 2, 0, 3]
    """
    if np.issubdtype(rows.dtype, np.integer) and rows.size and 0 <= rows.min():
        if rows.max() < 1 << _KEY_BITS:  # vertex ids: the values are their own ranks
            r = rows.astype(np.int64)
            key = (r[:, 0] << (2 * _KEY_BITS)) | (r[:, 1] << _KEY_BITS) | r[:, 2]
            return np.argsort(key, kind="stable")
    if rows.dtype == np.float32 and rows.shape[0] < 1 << 32:  # vertex positions
        key = [float_order_key(rows[:, c]) for c in range(3)]  # (N,) uint32 each
        order = stable_argsort_u32(key[2])
        xy = (key[0].astype(np.uint64) << np.uint64(32)) | key[1].astype(np.uint64)
        return order[np.argsort(xy[order], kind="stable")]
    ranks = []
    for c in range(3):
        values, rank = np.unique(rows[:, c], return_inverse=True)
        if values.shape[0] >= 1 << _KEY_BITS:
            return np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
        ranks.append(rank.reshape(-1).astype(np.int64))
    key = (ranks[0] << (2 * _KEY_BITS)) | (ranks[1] << _KEY_BITS) | ranks[2]
    return np.argsort(key, kind="stable")
