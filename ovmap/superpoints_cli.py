"""`ovmap-superpoints`: a mesh's Felzenszwalb superpoints written as ScanNet's ``*.segs.json``.

A drop-in for ScanNet's Segmentator tool::

    ovmap-superpoints scene0000_00_vh_clean_2.ply --k-thresh 0.01 --seg-min-verts 20
    # → scene0000_00_vh_clean_2.0.010000.segs.json next to the mesh

``--k-thresh`` defaults to OV-MAP's 0.05 (ScanNet's released files used 0.01). ``--tie-order
std_sort`` orders edges of equal weight as the tool's ``std::sort`` (built with g++) does, so the
file equals the tool's on meshes with exact ties too; the default ``stable`` keeps face order.
``--out`` may not be the mesh itself.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from eval.io import same_file
from ovmap.data.segs import write_segs_json
from ovmap.errors import InputError, OvmapError
from ovmap.ops.superpoints import TIE_ORDERS, segment_mesh
from ovmap.utils.cli import fail

PROG = "ovmap-superpoints"


def default_out_path(mesh: Path, k_thresh: float) -> Path:
    """``<mesh stem>.<k_thresh:.6f>.segs.json`` beside the mesh, as the Segmentator names it.

    Example:
        >>> default_out_path(Path("scans/scene0000_00_vh_clean_2.ply"), 0.01).as_posix()
        'scans/scene0000_00_vh_clean_2.0.010000.segs.json'
    """
    return mesh.with_name(f"{mesh.stem}.{k_thresh:.6f}.segs.json")


def scene_id_of(mesh: Path) -> str:
    """The scene id of a mesh file: its stem up to the first ``_vh``, else the whole stem.

    Example:
        >>> scene_id_of(Path("scene0000_00_vh_clean_2.ply")), scene_id_of(Path("room.ply"))
        ('scene0000_00', 'room')
    """
    stem = mesh.stem
    cut = stem.find("_vh")
    return stem[:cut] if cut > 0 else stem


def read_mesh(path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """Reads a triangle mesh with open3d: (N, 3) float32 vertices and (F, 3) int64 faces.

    Raises:
        InputError: the file is missing, unreadable, or has no vertices or no faces.
    """
    if not path.is_file():
        raise InputError("mesh file not found", path=path)
    import open3d as o3d  # heavy; only the CLI needs it

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = torch.from_numpy(np.asarray(mesh.vertices, dtype=np.float32))  # (N, 3)
    faces = torch.from_numpy(np.asarray(mesh.triangles, dtype=np.int64))  # (F, 3)
    if vertices.shape[0] == 0:
        raise InputError(
            "could not read a mesh (no vertices); is it a PLY/OBJ/OFF mesh?", path=path
        )
    if faces.shape[0] == 0:
        raise InputError(f"{path} has no faces (vertices only: a point cloud, not a mesh)")
    return vertices, faces


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Felzenszwalb superpoints of a mesh (ScanNet Segmentator semantics), "
        "written as ScanNet's *.segs.json.",
    )
    parser.add_argument("mesh", type=Path, help="triangle mesh (.ply)")
    parser.add_argument(
        "--k-thresh", type=float, default=0.05, help="Felzenszwalb k (default 0.05; ScanNet 0.01)"
    )
    parser.add_argument(
        "--seg-min-verts", type=int, default=20, help="minimum segment size (default 20)"
    )
    parser.add_argument(
        "--tie-order",
        choices=TIE_ORDERS,
        default="stable",
        help="order of edges of equal weight: stable (face order, default) or std_sort "
        "(libstdc++'s std::sort, as the Segmentator built with g++)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output file (default: <mesh stem>.<k:.6f>.segs.json next to the mesh)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs the CLI; returns the exit status (0 ok, 2 on a usage or input error)."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse printed usage and the error (or --help)
        return int(exc.code or 0)
    if not (math.isfinite(args.k_thresh) and args.k_thresh >= 0):
        return fail(PROG, f"--k-thresh must be a finite number >= 0; got {args.k_thresh}")
    if args.seg_min_verts < 0:
        return fail(PROG, f"--seg-min-verts must be >= 0; got {args.seg_min_verts}")
    out = args.out if args.out is not None else default_out_path(args.mesh, args.k_thresh)
    if same_file(out, args.mesh):
        given = "--out" if args.out is not None else "the default --out (a link to the mesh?)"
        return fail(PROG, f"{given} {out} is the input mesh {args.mesh}; choose another path")
    try:
        t0 = time.perf_counter()
        points, faces = read_mesh(args.mesh)
        t1 = time.perf_counter()
        seg = segment_mesh(
            points, faces, args.k_thresh, args.seg_min_verts, tie_order=args.tie_order
        )
        t2 = time.perf_counter()
        write_segs_json(out, seg, scene_id_of(args.mesh), args.k_thresh, args.seg_min_verts)
    except OvmapError as exc:
        return fail(PROG, str(exc))
    except OSError as exc:
        return fail(PROG, f"cannot write {out}: {exc.strerror or exc}")
    segments = int(torch.unique(seg).numel())
    print(
        f"{segments} segments on {points.shape[0]} vertices / {faces.shape[0]} faces "
        f"(k_thresh={args.k_thresh:g}, seg_min_verts={args.seg_min_verts}) "
        f"in {t2 - t1:.2f} s (read {t1 - t0:.2f} s) → {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
