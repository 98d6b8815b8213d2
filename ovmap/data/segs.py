"""ScanNet's ``*.segs.json`` superpoint files: read and written (the mesh segmentation itself is
the op ``ovmap.ops.superpoints.segment_mesh``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.utils.io import read_text, write_text_atomic

#: The ``params`` ScanNet's released ``*.segs.json`` files carry, as strings (the segmentation
#: tool of the ScanNet toolkit writes them so). Only kThresh and segMinVerts are ours.
SEGS_JSON_DEFAULT_PARAMS = {
    "kThresh": "0.0001",
    "segMinVerts": "20",
    "minPoints": "750",
    "maxPoints": "30000",
    "thinThresh": "0.05",
    "flatThresh": "0.001",
    "minLength": "0.02",
    "maxLength": "1",
}


def read_segs_json(path: str | Path, num_points: int | None = None) -> Tensor:
    """Reads a ScanNet ``*.segs.json`` file's ``segIndices``.

    Args:
        path: the file.
        num_points: when given, the number of vertices the file must cover.

    Returns:
        (N,) int64 segment id per vertex, as stored (ScanNet: root vertex indices).

    Raises:
        InputError: naming the file, when it is missing, not JSON, or has no valid
            ``segIndices`` (a non-empty list of integers >= 0, of length ``num_points``).
    """
    path = Path(path)
    text = read_text(path, "segs.json file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc})", path=path) from None
    if not isinstance(data, dict) or "segIndices" not in data:
        raise InputError("not a segs.json file: no 'segIndices' key", path=path)
    raw = data["segIndices"]
    if not isinstance(raw, list) or not raw:
        raise InputError("'segIndices' must be a non-empty list of integers", path=path)
    if any(isinstance(x, bool) or not isinstance(x, int) for x in raw):
        raise InputError("'segIndices' must hold only integers", path=path)
    try:
        seg = np.asarray(raw, dtype=np.int64)
    except OverflowError:
        raise InputError("'segIndices' holds integers beyond int64", path=path) from None
    if int(seg.min()) < 0:
        raise InputError(f"'segIndices' must be >= 0; found {int(seg.min())}", path=path)
    if num_points is not None and seg.shape[0] != num_points:
        raise InputError(
            f"'segIndices' has {seg.shape[0]} entries but the mesh has {num_points} vertices",
            path=path,
        )
    return torch.from_numpy(seg)


def write_segs_json(
    path: str | Path,
    seg_indices: Tensor,
    scene_id: str,
    k_thresh: float,
    seg_min_verts: int,
) -> None:
    """Writes ``segIndices`` atomically in ScanNet's ``*.segs.json`` format.

    ``params`` holds every key of ScanNet's files, as strings like theirs; ``kThresh`` (written
    as C++ streams a float, ``"0.05"``) and ``segMinVerts`` are ours, the rest keep ScanNet's
    values (``SEGS_JSON_DEFAULT_PARAMS``).

    Args:
        path: the file to write (parent folders are made).
        seg_indices: (N,) integer segment id per vertex.
        scene_id: the ``sceneId`` field (``scene0000_00``).
        k_thresh: the k the segments were made with.
        seg_min_verts: the minimum segment size they were made with.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     write_segs_json(f"{tmp}/s.segs.json", torch.tensor([3, 3, 0]), "s", 0.05, 20)
        ...     read_segs_json(f"{tmp}/s.segs.json").tolist()
        [3, 3, 0]
    """
    if not isinstance(seg_indices, Tensor) or seg_indices.ndim != 1:
        raise InputError("seg_indices must be an (N,) integer tensor")
    if seg_indices.is_floating_point() or seg_indices.dtype == torch.bool:
        raise InputError(f"seg_indices must be integers; got {seg_indices.dtype}")
    params = dict(SEGS_JSON_DEFAULT_PARAMS)
    params["kThresh"] = f"{float(k_thresh):g}"
    params["segMinVerts"] = str(int(seg_min_verts))
    body = {
        "params": params,
        "sceneId": str(scene_id),
        "segIndices": seg_indices.to(torch.int64).cpu().tolist(),
    }
    write_text_atomic(path, json.dumps(body, separators=(",", ":")))
