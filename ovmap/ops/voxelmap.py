"""A cloud that grows from depth frames: one point per occupied voxel, ids stable as it grows.

``VoxelCloud`` is the scene cloud of live mapping without a prior (``ovmap.live``): each frame's
valid depth pixels (every ``stride``-th row and column, up to ``max_depth``) are unprojected to
the world and binned into voxels of edge ``voxel``. A voxel seen for the first time becomes a new
point with the next id (ids 0..N-1 in order of first sight, never renumbered, so 3D masks lifted
on an earlier cloud stay valid); its position and colour are the running means of the samples
that fell in it. Two implementations give the same bits (``backend``): on the CPU a numba pass
over the pixels with hash tables of the voxel keys (``ovmap.ops.voxelmap_numba``); on any device
tensor ops with a sorted key array searched by ``torch.searchsorted``. Both do every multiply,
add, divide and square root of a sample in the same order, unfused.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops import voxelmap_numba as _nb
from ovmap.utils.params import Backend, Metres, Range, checked

_BITS = 21
_OFFSET = 1 << (_BITS - 1)  # voxel coordinates in [-2^20, 2^20) (±20 km at 2 cm voxels)
_FAR = "a depth point lies more than {:.0f} m from the world origin; are the poses in metres?"


def voxel_keys(points: Tensor, voxel: float) -> Tensor:
    """(P,) int64 key of the voxel of each point (P, 3), 21 bits an axis.

    Raises:
        InputError: a point lies too far from the origin for the key (|x| / voxel >= 2^20).

    Example:
        >>> k = voxel_keys(torch.tensor([[0.01, 0.0, 0.0], [0.015, 0.0, 0.0], [0.03, 0, 0]]), 0.02)
        >>> bool(k[0] == k[1]), bool(k[0] == k[2])
        (True, False)
    """
    ijk = torch.floor(points / voxel).long() + _OFFSET
    if ijk.numel() and (int(ijk.min()) < 0 or int(ijk.max()) >= (1 << _BITS)):
        raise InputError(_FAR.format(_OFFSET * voxel))
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def _sqrt(x: Tensor) -> Tensor:
    """The correctly rounded square root, as IEEE 754 and numba give it: torch's CPU kernel
    (MKL's vector maths) is an ulp off in about one value in a hundred; CUDA's is exact."""
    if x.device.type == "cpu":
        return torch.from_numpy(np.sqrt(x.contiguous().numpy()))
    return x.sqrt()


class VoxelCloud:
    """A point cloud grown from posed depth frames, one point per voxel, with stable ids.

    Args:
        voxel: voxel edge in metres (the cloud's spacing). The default, 3 cm, is about the
            vertex spacing of the synthetic and ScanNet-format scenes, keeps a room near 140k
            points (a snapshot within 1 s on 2 CPU cores) and scored as 2 cm did
            (``experiments/live_quality.py``); 2 cm is closer to ScanNet's own meshes.
        stride: every ``stride``-th depth row and column is unprojected (2 = a quarter of the
            pixels; at 640×480 and 2 cm voxels each voxel still gets several samples).
        max_depth: depth beyond this (metres) is ignored (sensor noise grows with depth).
        device: where the cloud lives.
        surface_tol: metres; a sample this close in depth to the surface the cloud already
            shows at its pixel (``integrate``'s ``known``) adds nothing. None = off.
        backend: ``auto`` (``numba`` on the CPU, ``torch`` elsewhere), ``numba`` (the CPU
            kernels, about 10× faster there) or ``torch`` (tensor ops, any device); the same
            cloud either way.

    Attributes:
        num_points: N, points so far.

    Example:
        >>> cloud = VoxelCloud(voxel=0.1, stride=1)
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2, 1], [0, 0, 1]])
        >>> cloud.integrate(torch.ones(3, 3), K, torch.eye(4))
        9
        >>> cloud.integrate(torch.ones(3, 3), K, torch.eye(4))  # the same voxels again
        0
        >>> cloud.points.shape, cloud.counts.tolist()
        (torch.Size([9, 3]), [2, 2, 2, 2, 2, 2, 2, 2, 2])
    """

    @checked("live.cloud")
    def __init__(
        self,
        voxel: Metres = 0.03,
        stride: Annotated[int, Range(ge=1)] = 2,
        max_depth: Metres = 4.0,
        device: torch.device | str = "cpu",
        surface_tol: Annotated[float, Range(ge=0, what="metres")] | None = 0.05,
        backend: Backend = "auto",
    ):
        self.voxel = float(voxel)
        self.stride = stride
        self.max_depth = float(max_depth)
        self.surface_tol = None if surface_tol is None else float(surface_tol)
        self.device = torch.device(device)
        if backend == "numba" and self.device.type != "cpu":
            raise InputError(f"backend='numba' grows a cloud on the CPU; got device {self.device}")
        if backend == "auto":
            backend = "numba" if self.device.type == "cpu" else "torch"
        self.backend = backend
        self.num_points = 0
        # torch: the sorted voxel keys and the point of each; numba: a hash table of
        # (key, point) rows, at most half full
        self._keys = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._ids = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._table = torch.from_numpy(_nb.empty_table(1024)) if backend == "numba" else None
        self._sum = torch.zeros((0, 3), dtype=torch.float64, device=self.device)
        self._rgb_sum = torch.zeros((0, 3), dtype=torch.float64, device=self.device)
        self._view_sum = torch.zeros((0, 3), dtype=torch.float64, device=self.device)
        self._count = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._wsum = torch.zeros(0, dtype=torch.float64, device=self.device)
        self._points: Tensor | None = None
        self._grids: dict[tuple, tuple[Tensor, Tensor]] = {}
        self._scratch: tuple | None = None  # numba: ((H, W), the frame work arrays)

    @property
    def points(self) -> Tensor:
        """(N, 3) float32 world positions: each voxel's mean sample, weighted by 1 / z⁴ (the
        inverse variance of depth noise that grows with z², as structured-light and stereo
        sensors' does)."""
        if self._points is None or self._points.shape[0] != self.num_points:
            n = self.num_points
            self._points = (self._sum[:n] / self._wsum[:n, None]).to(torch.float32)
        return self._points

    @property
    def colors(self) -> Tensor:
        """(N, 3) uint8 mean colour of each point's samples (0 where none had colour)."""
        n = self.num_points
        return (self._rgb_sum[:n] / self._count[:n, None]).round().clamp(0, 255).to(torch.uint8)

    @property
    def view_dirs(self) -> Tensor:
        """(N, 3) float32 sum of the unit directions from each point's samples to their
        cameras (which side of the surface was seen; ``segment_cloud`` orients normals by it)."""
        return self._view_sum[: self.num_points].to(torch.float32)

    @property
    def counts(self) -> Tensor:
        """(N,) int64 depth samples that fell in each point's voxel."""
        return self._count[: self.num_points]

    def _grid(self, h: int, w: int) -> tuple[Tensor, Tensor]:
        key = (h, w)
        if key not in self._grids:
            rows = torch.arange(0, h, self.stride, device=self.device)
            cols = torch.arange(0, w, self.stride, device=self.device)
            v, u = torch.meshgrid(rows, cols, indexing="ij")
            self._grids[key] = (u.to(torch.float64), v.to(torch.float64))
        return self._grids[key]

    def integrate(
        self,
        depth: Tensor,
        K: Tensor,
        cam_to_world: Tensor,
        rgb: Tensor | None = None,
        rgb_K: Tensor | None = None,
        known: Tensor | None = None,
    ) -> int:
        """Adds a frame's depth to the cloud and returns how many points it created.

        Args:
            depth: (H, W) metres, 0 = invalid.
            K: (3, 3) intrinsics of ``depth``.
            cam_to_world: (4, 4) camera-to-world pose, OpenCV axes.
            rgb: (Hc, Wc, 3) uint8 colour, sampled at each depth pixel's nearest colour pixel;
                None = no colour (the samples add black).
            rgb_K: (3, 3) intrinsics of ``rgb``; None = ``K`` (same grid).
            known: (H, W) depth of the cloud as it stands, rendered in this camera (0 = no
                point there); a sample within ``surface_tol`` of it shows a surface the cloud
                already has: it refines the voxel it falls in when that voxel has a point, and
                makes no new one, so noisy depth does not thicken seen surfaces into shells of
                voxels. None = every sample may make a point.
        """
        if self.backend == "numba":
            return self._integrate_numba(depth, K, cam_to_world, rgb, rgb_K, known)
        return self._integrate_torch(depth, K, cam_to_world, rgb, rgb_K, known)

    def _integrate_torch(self, depth, K, cam_to_world, rgb, rgb_K, known) -> int:
        h, w = depth.shape
        u, v = self._grid(h, w)
        d = depth.to(self.device)[:: self.stride, :: self.stride].to(torch.float64)
        valid = (d > 0) & (d <= self.max_depth) & torch.isfinite(d)
        explained = torch.zeros_like(valid)
        if known is not None and self.surface_tol is not None:
            kd = known.to(self.device)[:: self.stride, :: self.stride].to(torch.float64)
            explained = (kd > 0) & ((d - kd).abs() <= self.surface_tol)
        z, u, v, explained = d[valid], u[valid], v[valid], explained[valid]
        if z.numel() == 0:
            return 0
        Kd = K.to(self.device, torch.float64)
        cam = torch.stack(
            [(u - Kd[0, 2]) / Kd[0, 0] * z, (v - Kd[1, 2]) / Kd[1, 1] * z, z], dim=1
        )  # (P, 3)
        pose = cam_to_world.to(self.device, torch.float64)
        R, t = pose[:3, :3], pose[:3, 3]
        # x·R[:, 0] + y·R[:, 1] + z·R[:, 2] + t, in that order (a GEMM's order is its own)
        world = cam[:, 0:1] * R[:, 0] + cam[:, 1:2] * R[:, 1] + cam[:, 2:3] * R[:, 2] + t
        uniq, inv = torch.unique(voxel_keys(world, self.voxel), return_inverse=True)
        m = uniq.shape[0]
        pos = torch.searchsorted(self._keys, uniq).clamp_max(max(self._keys.shape[0] - 1, 0))
        hit = (
            self._keys[pos] == uniq
            if self._keys.numel()
            else torch.zeros(m, dtype=torch.bool, device=self.device)
        )
        # a voxel the cloud lacks is made only by a sample its surface does not explain
        unexplained = torch.zeros(m, dtype=torch.bool, device=self.device)
        unexplained[inv[~explained]] = True
        keep_voxel = hit | unexplained  # (m,)
        keep = keep_voxel[inv]  # (P,) samples that land in a kept voxel
        if not bool(keep.all()):
            old = keep_voxel.nonzero().squeeze(1)
            remap = torch.full((m,), -1, dtype=torch.int64, device=self.device)
            remap[old] = torch.arange(old.numel(), device=self.device)
            uniq, hit, pos = uniq[old], hit[old], pos[old]
            inv = remap[inv[keep]]
            world, cam, z = world[keep], cam[keep], z[keep]
            m = uniq.shape[0]
        if m == 0:
            return 0
        inv_z = 1.0 / z.clamp_min(0.1)
        inv_z2 = inv_z * inv_z
        weight = inv_z2 * inv_z2  # 1 / z⁴: the inverse variance of noise growing with z²
        cnt = torch.bincount(inv, minlength=m)
        wsums = torch.zeros(m, dtype=torch.float64, device=self.device).index_add_(0, inv, weight)
        sums = torch.zeros((m, 3), dtype=torch.float64, device=self.device).index_add_(
            0, inv, world * weight[:, None]
        )
        to_cam = t - world  # (P, 3), unit length below
        dx, dy, dz = to_cam.unbind(1)
        to_cam = to_cam / _sqrt((dx * dx + dy * dy) + dz * dz).clamp_min(1e-12)[:, None]
        view_sums = torch.zeros_like(sums).index_add_(0, inv, to_cam)
        rgb_sums = torch.zeros_like(sums)
        if rgb is not None:
            rgb_sums.index_add_(0, inv, self._sample_colour(rgb, Kd, rgb_K, cam))

        ids = torch.empty(m, dtype=torch.int64, device=self.device)
        ids[hit] = self._ids[pos[hit]]
        fresh = (~hit).nonzero().squeeze(1)
        n_new = int(fresh.numel())
        ids[fresh] = self.num_points + torch.arange(n_new, device=self.device)
        self._grow(self.num_points + n_new)
        self._sum.index_add_(0, ids, sums)
        self._wsum.index_add_(0, ids, wsums)
        self._rgb_sum.index_add_(0, ids, rgb_sums)
        self._view_sum.index_add_(0, ids, view_sums)
        self._count.index_add_(0, ids, cnt)
        if n_new:
            keys = torch.cat([self._keys, uniq[fresh]])
            order = torch.argsort(keys)
            self._keys = keys[order]
            self._ids = torch.cat([self._ids, ids[fresh]])[order]
        self.num_points += n_new
        self._points = None
        return n_new

    def _bin_frame(self, depth, K, cam_to_world, rgb, rgb_K, known) -> tuple[int, tuple]:
        """The numba pass over the frame's pixels (``voxelmap_numba.bin_frame``): m, and the
        work arrays whose first m rows are the frame's voxels."""

        def array(t: Tensor, float_only: bool = True) -> np.ndarray:
            t = t.detach().cpu()
            if float_only and t.dtype not in (torch.float32, torch.float64):
                t = t.to(torch.float64)
            return t.contiguous().numpy()

        Kd = K.detach().cpu().to(torch.float64)
        pose = cam_to_world.detach().cpu().to(torch.float64)
        use_known = known is not None and self.surface_tol is not None
        use_rgb = rgb is not None
        Kc = Kd if rgb_K is None else rgb_K.detach().cpu().to(torch.float64)
        h, w = depth.shape
        if self._scratch is None or self._scratch[0] != (h, w):
            self._scratch = ((h, w), _nb.scratch(h, w, self.stride))
        work = self._scratch[1]
        m, status = _nb.bin_frame(
            array(depth),
            array(known) if use_known else np.zeros((1, 1), np.float32),
            use_known,
            self.stride,
            self.max_depth,
            0.0 if self.surface_tol is None else self.surface_tol,
            float(Kd[0, 0]),
            float(Kd[1, 1]),
            float(Kd[0, 2]),
            float(Kd[1, 2]),
            pose[:3, :3].contiguous().numpy(),
            pose[:3, 3].contiguous().numpy(),
            self.voxel,
            array(rgb, False) if use_rgb else np.zeros((1, 1, 3), np.uint8),
            use_rgb,
            float(Kc[0, 0]),
            float(Kc[1, 1]),
            float(Kc[0, 2]),
            float(Kc[1, 2]),
            *work,
        )
        if status:
            raise InputError(_FAR.format(_OFFSET * self.voxel))
        return m, work

    def _integrate_numba(self, depth, K, cam_to_world, rgb, rgb_K, known) -> int:
        m, work = self._bin_frame(depth, K, cam_to_world, rgb, rgb_K, known)
        keys, count, wsum, sums, view, colour, unexplained = work[2:]
        if m == 0:
            return 0
        ids = np.empty(m, np.int64)
        fresh = _nb.look_up(self._table.numpy(), keys, unexplained, m, ids)
        n_new = int(fresh.shape[0])
        fresh = fresh[np.argsort(keys[fresh])]  # fresh voxels take their ids in key order
        ids[fresh] = self.num_points + np.arange(n_new)
        self._grow(self.num_points + n_new)
        if 2 * (self.num_points + n_new) > self._table.shape[0]:
            size = self._table.shape[0]
            while 2 * (self.num_points + n_new) > size:
                size *= 2
            self._table = torch.from_numpy(_nb.rehash(self._table.numpy(), size))
        _nb.insert(self._table.numpy(), keys[fresh], ids[fresh])
        _nb.add_frame(
            ids,
            m,
            count,
            wsum,
            sums,
            view,
            colour,
            self._count.numpy(),
            self._wsum.numpy(),
            self._sum.numpy(),
            self._view_sum.numpy(),
            self._rgb_sum.numpy(),
        )
        self.num_points += n_new
        self._points = None
        return n_new

    def _sample_colour(self, rgb: Tensor, Kd: Tensor, rgb_K: Tensor | None, cam: Tensor) -> Tensor:
        """(P, 3) float64 colour of each camera point at its nearest colour pixel."""
        hc, wc = rgb.shape[:2]
        Kc = Kd if rgb_K is None else rgb_K.to(self.device, torch.float64)
        uc = torch.round(cam[:, 0] / cam[:, 2] * Kc[0, 0] + Kc[0, 2]).long().clamp(0, wc - 1)
        vc = torch.round(cam[:, 1] / cam[:, 2] * Kc[1, 1] + Kc[1, 2]).long().clamp(0, hc - 1)
        return rgb.to(self.device)[vc, uc].to(torch.float64)

    def _grow(self, n: int) -> None:
        cap = self._count.shape[0]
        if n <= cap:
            return
        cap = max(n, 2 * cap, 4096)

        def grown(t: Tensor) -> Tensor:
            out = torch.zeros((cap, *t.shape[1:]), dtype=t.dtype, device=self.device)
            out[: t.shape[0]] = t
            return out

        self._sum, self._wsum, self._rgb_sum, self._view_sum, self._count = (
            grown(self._sum),
            grown(self._wsum),
            grown(self._rgb_sum),
            grown(self._view_sum),
            grown(self._count),
        )

    def nbytes(self) -> int:
        """Bytes held by the cloud's buffers (the numba backend's frame work arrays included:
        about 11 MB for 640×480 frames at stride 2)."""
        ts = (self._keys, self._ids, self._sum, self._wsum, self._rgb_sum, self._view_sum)
        ts = (*ts, self._count) + (() if self._table is None else (self._table,))
        work = 0 if self._scratch is None else sum(a.nbytes for a in self._scratch[1])
        return sum(t.element_size() * t.numel() for t in ts) + work
