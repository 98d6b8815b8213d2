"""A TSDF mesh fused from a scene's frames and cached beside it, for datasets that bring no mesh.

The mesh is written as ``<folder>/mesh_tsdf.ply`` with what made it in ``mesh_tsdf.json``; it is
reused while that record equals the wanted one and no input file is newer than the mesh, and
fused again otherwise. ``dataset=folder`` and ``dataset=rosbag`` share it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

from ovmap.data.imageio import MeshData, read_mesh, write_mesh
from ovmap.ops.tsdf import RGBDFrame, fuse_tsdf
from ovmap.utils.io import write_json_atomic

TSDF_MESH = "mesh_tsdf.ply"
TSDF_META = "mesh_tsdf.json"


def cached_tsdf_mesh(
    frames: Sequence[RGBDFrame],
    folder: Path,
    voxel: float,
    trunc: float,
    max_depth: float,
    key: dict,
    inputs: Sequence[Path],
    label: str,
    reason: str,
    log: logging.Logger,
) -> tuple[MeshData, Path, str]:
    """The scene's TSDF mesh: the cached one when still valid, else fused now and cached.

    Args:
        frames: the posed RGB-D frames to fuse (read one at a time).
        folder: where ``mesh_tsdf.ply`` / ``mesh_tsdf.json`` live (created when missing).
        voxel, trunc, max_depth: ``fuse_tsdf``'s voxel size, truncation and depth cut-off (m).
        key: JSON-able description of everything else that changes the mesh (frames, depth
            scale, ...); the cache is reused only when it was made with the same key.
        inputs: files the frames come from; one newer than the cached mesh makes it stale.
        label: what to name in log lines (``"folder scan1"``).
        reason: why a mesh is fused, for the log (``"no mesh.ply / cloud.ply"``).
        log: the calling loader's logger.

    Returns:
        (the mesh as read back from the PLY, its path, ``"tsdf"`` when fused now or
        ``"tsdf-cached"`` when reused).
    """
    path, meta_path = folder / TSDF_MESH, folder / TSDF_META
    want = {"voxel": float(voxel), "trunc": float(trunc), "max_depth": float(max_depth), **key}
    if path.is_file() and meta_path.is_file():
        try:
            have = json.loads(meta_path.read_text())
        except json.JSONDecodeError:
            have = None
        newest = max((p.stat().st_mtime_ns for p in inputs), default=0)
        if have == want and newest <= path.stat().st_mtime_ns:
            log.info("%s: reusing cached TSDF mesh %s", label, path)
            return read_mesh(path), path, "tsdf-cached"
        log.info("%s: cached TSDF mesh is stale (frames or parameters changed)", label)
    log.info(
        "%s: %s, fusing %d frames by TSDF (voxel %.3f m, trunc %.3f m, max depth %.1f m)",
        label,
        reason,
        len(frames),
        voxel,
        trunc,
        max_depth,
    )
    mesh = fuse_tsdf(frames, voxel, trunc, max_depth)
    meta_path.unlink(missing_ok=True)  # a mesh without its record is never trusted
    write_mesh(path, mesh.points, mesh.colors, mesh.faces)
    write_json_atomic(meta_path, want)
    log.info("%s: wrote %s (%d vertices)", label, path, mesh.points.shape[0])
    # read back so a fresh build and a cached load give identical tensors
    return read_mesh(path), path, "tsdf"
