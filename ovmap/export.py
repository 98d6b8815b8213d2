"""Exports of an InstanceMap: ScanNet benchmark prediction files and a PLY coloured by instance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from eval.errors import EvalInputError
from eval.io import write_predictions
from ovmap.data.plyio import write_ply
from ovmap.data.types import check_tensor
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.viz import instance_palette

_PLY_COLOURS = ("instance", "rgb")


def export_benchmark(
    imap: InstanceMap,
    out_dir: str | Path,
    label_ids: Tensor | None = None,
    uniform_scores: bool = False,
    scores: Tensor | None = None,
) -> Path:
    """Writes the map as ScanNet benchmark predictions, one mask per instance.

    Writes ``<out_dir>/pred_mask/<scene>_<k:03d>.txt`` (one 0/1 per point of ``imap``, which
    must be the mesh vertices the GT refers to) and ``<out_dir>/<scene>.txt`` with lines
    ``pred_mask/<scene>_<k:03d>.txt <label_id> <score>``, every file atomically
    (``eval.io.write_predictions``).

    Args:
        imap: the map (K instances over N points).
        out_dir: the prediction folder, shared by all scenes of a run.
        label_ids: (K,) integer class id per instance (e.g. from open-vocabulary queries);
            None writes 0 for all, which the class-agnostic benchmark ignores (it relabels every
            prediction to its one class) but a semantic benchmark would score as wrong.
        uniform_scores: write 1.0 for every instance (as OV-MAP and OpenMask3D evaluate) instead
            of ``imap.scores``.
        scores: (K,) scores to write instead of ``imap.scores`` (a semantic benchmark's
            ``eval.semantic_score``); ignored with ``uniform_scores``.

    Returns:
        The path of ``<out_dir>/<scene>.txt``.
    """
    k = imap.num_instances
    if label_ids is None:
        labels = np.zeros(k, dtype=np.int64)
    else:
        integers = (torch.int16, torch.int32, torch.int64, torch.uint8)
        check_tensor("label_ids", label_ids, (k,), integers, f"instance map {imap.scene_name}")
        labels = label_ids.cpu().numpy().astype(np.int64)
    if uniform_scores:
        scores = np.ones(k)
    else:
        given = imap.scores if scores is None else scores
        check_tensor("scores", given, (k,), None, f"instance map {imap.scene_name}")
        scores = given.detach().cpu().numpy().astype(np.float64)
    masks = imap.masks().cpu().numpy()  # (K, N)
    try:
        return write_predictions(out_dir, imap.scene_name, masks, labels, scores)
    except EvalInputError as exc:  # scene name with spaces, non-finite scores
        raise InputError(str(exc)) from exc


def export_ply(
    imap: InstanceMap,
    path: str | Path,
    faces: Tensor | None = None,
    colors: str = "instance",
) -> Path:
    """Writes the map's points (a mesh when ``faces`` is given) as a binary little-endian PLY.

    Each vertex has ``x y z`` (float32 metres), ``red green blue`` (uchar) and ``instance``
    (int32, -1 = none); faces are ``vertex_indices`` lists of 3. open3d, MeshLab and Blender
    read the file (open3d skips the ``instance`` property).

    Args:
        imap: the map (N points).
        path: the ``.ply`` file, written atomically.
        faces: (F, 3) int64 triangles indexing the map's points (``scene.faces``), or None.
        colors: ``"instance"`` (``ovmap.viz.instance_palette``; unassigned points light grey)
            or ``"rgb"`` (the points' own colours).

    Returns:
        ``path``.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InputError(f"export_ply writes .ply files; got {path.name}")
    if colors not in _PLY_COLOURS:
        raise InputError(f"colors must be one of {_PLY_COLOURS}; got {colors!r}")
    n = imap.points.shape[0]
    where = f"instance map {imap.scene_name}"
    if faces is not None:
        check_tensor("faces", faces, (None, 3), (torch.int64, torch.int32), where)
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= n):
            raise InputError(f"{where}: faces index outside 0..{n - 1}")
    ids = imap.point_instance.cpu()
    rgb = instance_palette(ids) if colors == "instance" else imap.colors.cpu()  # (N, 3)

    return write_ply(
        path,
        imap.points,
        rgb,
        faces,
        alpha=False,
        extra={"instance": ids.to(torch.int32)},
        comment=f"ovmap instance map {imap.scene_name}: instance -1 = none",
    )
