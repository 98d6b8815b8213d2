"""Scene writers for tests: a ``Scene`` (e.g. a synthetic one) written in ScanNet's, Replica's or
the own-folder layout, so the loaders of ``ovmap.data`` can read it back.

The low-level file formats these use (PLY, segs.json, label map, depth PNG, poses) are written by
``ovmap.data``'s own I/O functions; what lives here is only the arrangement of a whole scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from eval.classes import scannet200_classes
from ovmap.data import scannet
from ovmap.data.imageio import write_color, write_depth, write_mesh, write_pose_txt, write_traj_txt
from ovmap.data.labels import write_label_map
from ovmap.data.plyio import write_ply
from ovmap.data.segs import write_segs_json
from ovmap.data.types import Scene
from ovmap.errors import InputError
from ovmap.ops.superpoints import segment_mesh
from ovmap.utils.io import atomic_path, write_json_atomic, write_text_atomic


def _write_matrix(path: Path, m: Tensor | np.ndarray) -> None:
    m = np.asarray(m, dtype=np.float64)
    write_text_atomic(path, "\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n")


def _as_4x4(k: Tensor) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = k.double().cpu().numpy()
    return out


def _aggregation(name: str, segs: Tensor, gt: Tensor) -> dict:
    """segGroups from per-vertex GT: each segment goes to its majority GT id (0 = none)."""
    values, inverse = torch.unique(segs, return_inverse=True)  # (S,), (N,)
    span = int(gt.max()) + 1
    pair, counts = torch.unique(inverse * span + gt, return_counts=True)  # (P,)
    seg_of, gt_of = pair // span, pair % span
    order = torch.argsort(seg_of * (counts.max() + 1) + counts, stable=True)  # last = majority
    majority = torch.zeros(values.shape[0], dtype=torch.int64)
    majority[seg_of[order]] = gt_of[order]  # later (larger count) writes win
    names = {c.id: c.name for c in scannet200_classes()}
    groups = []
    for k, gid in enumerate(torch.unique(majority[majority > 0]).tolist()):
        label, instance = divmod(gid, 1000)
        if instance < 1:
            raise InputError(f"scene {name}: GT id {gid} has instance 0; instances start at 1")
        segments = values[majority == gid].tolist()
        groups.append(
            {
                "id": k,
                "objectId": instance - 1,
                "segments": segments,
                "label": names.get(label, f"class {label}"),
            }
        )
    return {
        "sceneId": f"scannet.{name}",
        "appId": "ovmap.write_scannet_scene",
        "segGroups": groups,
        "segmentsFile": f"scannet.{name}_vh_clean_2.0.010000.segs.json",
    }


def write_scannet_scene(scene: Scene, root: str | Path, stride_written: int = 1) -> Path:
    """Writes a ``Scene`` in ScanNet's layout under ``root/scans/<scene.name>/`` (tests, benchmarks).

    Writes the PLY mesh, segs.json (``segment_mesh(points, faces, 0.01, 20)``, as ScanNet's),
    the aggregation (each GT instance takes the segments whose majority GT it is; labels as
    ScanNet200 class names), ``<scene>.txt``, the SensReader export (``color/<t>.jpg``,
    ``depth/<t>.png`` in mm, ``pose/<t>.txt``, ``intrinsic/``) for every ``stride_written``-th
    frame t, and ``root/scannetv2-labels.combined.tsv`` with the ScanNet200 classes. Without
    faces no segs/aggregation are written; without GT no aggregation.

    Args:
        scene: the scene; its frames must share one depth and one colour intrinsics.
        root: the dataset root.
        stride_written: write every n-th frame (file stems keep the original index).

    Returns:
        The scene folder.
    """
    stride = stride_written
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InputError(f"stride_written must be an int >= 1; got {stride!r}")
    root = Path(root)
    folder = root / "scans" / scene.name
    write_ply(scannet.mesh_path(folder), scene.points, scene.colors, scene.faces)
    if scene.faces is not None:
        segs = segment_mesh(scene.points, scene.faces, 0.01, 20)
        write_segs_json(scannet.segs_path(folder), segs, scene.name, 0.01, 20)
        if scene.gt is not None:
            agg = _aggregation(scene.name, segs.cpu(), scene.gt.instance_ids.cpu())
            write_json_atomic(scannet.aggregation_path(folder), agg)
    write_label_map(root, scannet200_classes())

    indices = list(range(0, len(scene.frames), stride))
    first = scene.frames[0]
    depth_K, color_K = first.K, first.color_K
    for t in indices:
        frame = scene.frames[t]
        if not (torch.equal(frame.K, depth_K) and torch.equal(frame.color_K, color_K)):
            raise InputError(f"scene {scene.name}: ScanNet's layout needs one intrinsics per scene")
        with atomic_path(folder / "color" / f"{t}.jpg") as tmp:
            Image.fromarray(frame.rgb.cpu().numpy()).save(tmp, format="JPEG", quality=95)
        mm = torch.round(frame.depth.cpu().double() * 1000.0).clamp(0, 65535)
        with atomic_path(folder / "depth" / f"{t}.png") as tmp:
            Image.fromarray(mm.numpy().astype(np.uint16)).save(tmp, format="PNG")
        _write_matrix(folder / "pose" / f"{t}.txt", frame.cam_to_world.double().cpu().numpy())
    _write_matrix(folder / "intrinsic" / "intrinsic_depth.txt", _as_4x4(depth_K))
    _write_matrix(folder / "intrinsic" / "intrinsic_color.txt", _as_4x4(color_K))
    _write_matrix(folder / "intrinsic" / "extrinsic_depth.txt", np.eye(4))
    _write_matrix(folder / "intrinsic" / "extrinsic_color.txt", np.eye(4))
    (hc, wc), (hd, wd) = first.rgb.shape[:2], first.depth.shape
    info = {
        "colorHeight": hc,
        "colorWidth": wc,
        "depthHeight": hd,
        "depthWidth": wd,
        "fx_color": float(color_K[0, 0]),
        "fy_color": float(color_K[1, 1]),
        "mx_color": float(color_K[0, 2]),
        "my_color": float(color_K[1, 2]),
        "fx_depth": float(depth_K[0, 0]),
        "fy_depth": float(depth_K[1, 1]),
        "mx_depth": float(depth_K[0, 2]),
        "my_depth": float(depth_K[1, 2]),
        "numColorFrames": len(indices),
        "numDepthFrames": len(indices),
        "axisAlignment": " ".join(f"{v:g}" for v in np.eye(4).reshape(-1)),
    }
    write_text_atomic(
        folder / f"{scene.name}.txt", "".join(f"{k} = {v}\n" for k, v in info.items())
    )
    return folder


def write_folder_scene(
    scene: Scene,
    folder: str | Path,
    depth_scale: float = 1000.0,
    color_ext: str = ".png",
    write_scene_mesh: bool = True,
    intrinsics_format: str = "json",
) -> Path:
    """Writes a scene's frames (and optionally its mesh as ``mesh.ply``) in the folder layout.

    Stems are ``%06d`` frame indices; intrinsics go to ``intrinsics.json`` (``"K"``, plus
    ``"color"`` when the frames carry ``rgb_K``) or ``intrinsics.txt`` (3×3; needs one size).

    Returns:
        ``folder``.
    """
    folder = Path(folder)
    for i in range(len(scene.frames)):
        f = scene.frames[i]
        stem = f"{i:06d}"
        write_color(folder / "color" / f"{stem}{color_ext}", f.rgb)
        write_depth(folder / "depth" / f"{stem}.png", f.depth, depth_scale)
        write_pose_txt(folder / "poses" / f"{stem}.txt", f.cam_to_world)
        if i == 0:
            K = f.K.to(torch.float64).tolist()
            if intrinsics_format == "json":
                obj: dict = {"K": K}
                if f.rgb_K is not None:
                    obj["color"] = {"K": f.rgb_K.to(torch.float64).tolist()}
                write_json_atomic(folder / "intrinsics.json", obj)
            else:
                write_text_atomic(
                    folder / "intrinsics.txt",
                    "".join(" ".join(repr(v) for v in r) + "\n" for r in K),
                )
    if write_scene_mesh:
        write_mesh(folder / "mesh.ply", scene.points, scene.colors, scene.faces)
    return folder


def write_replica_scene(
    scene: Scene,
    root: str | Path,
    name: str | None = None,
    depth_scale: float = 6553.5,
    gt_dir: str | Path | None = None,
) -> Path:
    """Writes a scene (e.g. a synthetic one) in the NICE-SLAM Replica layout.

    Colour is written as JPEG ``frame%06d.jpg``, depth as 16-bit ``depth%06d.png``, poses to
    ``traj.txt``, the mesh to ``<root>/<name>_mesh.ply`` and, when the scene has GT, ids to
    ``<gt_dir or root/ground_truth>/<name>.txt``. Frames must have colour and depth of one size.

    Returns:
        The scene folder ``<root>/<name>``.
    """
    root = Path(root)
    name = name or scene.name
    results = root / name / "results"
    results.mkdir(parents=True, exist_ok=True)
    for i in range(len(scene.frames)):
        f = scene.frames[i]
        if f.rgb_K is not None:
            raise InputError(f"frame {i}: the Replica layout needs colour and depth of one size")
        write_color(results / f"frame{i:06d}.jpg", f.rgb)
        write_depth(results / f"depth{i:06d}.png", f.depth, depth_scale)
    write_traj_txt(root / name / "traj.txt", scene.frames.poses())
    write_mesh(root / f"{name}_mesh.ply", scene.points, scene.colors, scene.faces)
    if scene.gt is not None:
        gt_folder = Path(gt_dir) if gt_dir is not None else root / "ground_truth"
        gt_folder.mkdir(parents=True, exist_ok=True)
        ids = scene.gt.instance_ids.tolist()
        write_text_atomic(gt_folder / f"{name}.txt", "".join(f"{v}\n" for v in ids))
    return root / name
