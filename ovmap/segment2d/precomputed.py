"""2D masks computed elsewhere (e.g. CropFormer), read from per-frame label PNGs (`segmenter=precomputed`)."""

from __future__ import annotations

import json
import logging
import math
import threading
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from PIL import Image

from ovmap.data.types import Frame, Masks2D, Scene, SceneStream
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter, format_cache_key
from ovmap.segment2d.filters import filter_masks
from ovmap.utils.io import atomic_path, write_json_atomic
from ovmap.utils.params import Fraction, Range, check, checked, choices

_LAYOUT = (
    "masks are expected as <scene folder>/{folder}/<frame stem>.png (a 16- or 8-bit "
    "single-channel label image, 0 = no mask, 1..M = masks) with an optional "
    '<frame stem>.json {{"scores": [...]}} (index i ↔ id i+1)'
)
_MAX_ID = 65535  # a 16-bit PNG holds ids up to this
IdOrder = Literal["descending", "ascending"]
BorderFrac = Annotated[float, Range(ge=0, le=0.5)]
"""``segmenter.border_frac``: the image border band, a share of its side."""
ID_ORDERS = choices(IdOrder)  # how a segmenter numbers its masks by score

logger = logging.getLogger(__name__)


class PrecomputedSegmenter(Segmenter):
    """Reads each frame's masks from ``<root>/<scene>/<folder>/<frame.name>.png``.

    The PNG is a single-channel label image (16-bit ``I;16``, 32-bit ``I`` or 8-bit ``L``),
    0 = no mask, 1..M = masks, painted like OV-MAP's CropFormer export (where masks overlap the
    higher score wins). An optional ``<frame.name>.json`` ``{"scores": [...]}`` gives mask i+1
    score ``scores[i]``; without it every mask scores 1.0 and M is the largest id in the image
    (logged once per scene, as a warning naming the mask folder). Masks scoring below
    ``min_score`` are dropped, and ids are renumbered 1..M' by descending score (stable: ties
    keep file order; ``id_order="ascending"`` numbers them by ascending score, as the released
    OV-MAP code numbers CropFormer's masks); every pixel keeps its mask.

    Args:
        root: folder holding one sub-folder per scene; None = the scene's own folder,
            ``scene.meta["root"]`` (set by the loaders).
        folder: the masks' sub-folder inside a scene's folder.
        min_score: lowest score kept (the released code keeps CropFormer masks >= 0.7 when it
            makes them; 0 = keep all).
        border_frac: the released code's border rule: masks with more than
            ``max_border_ratio`` of their pixels within ``border_frac`` of the image edges are
            dropped (it uses 0.02 and 0.7 on every frame's masks); 0 = off.
        max_border_ratio: see ``border_frac``.
        id_order: ``descending`` (id 1 = the highest score; the framework's order) or
            ``ascending`` (id 1 = the lowest, as the released code's ``get_cropformer``). Only
            the numbering changes, never a pixel's mask; it decides which mask the released
            lift's "first mask" bug (``lift.mask_filter.fraction_scope=frame``) and label ties of
            its kNN smoothing pick.

    Attributes:
        frames_without_scores: frames of the current scene read so far whose mask image has
            no score file (reset by ``prepare``; the warning is logged at the first).
    """

    name = "precomputed"
    cacheable = False  # the masks are files already
    threadsafe = True  # file reads; the per-scene count below is kept under a lock

    @checked("segmenter")
    def __init__(
        self,
        root: str | None = None,
        folder: str = "masks2d",
        min_score: Annotated[float, Range(finite=True)] = 0.0,
        border_frac: BorderFrac = 0.0,
        max_border_ratio: Fraction = 0.7,
        id_order: IdOrder = "descending",
    ):
        self.id_order = id_order
        if not folder or Path(folder).is_absolute():
            raise InputError(f"folder must be a relative sub-folder name; got {folder!r}")
        self.root = None if root is None else str(root)
        self.folder = str(folder)
        self.min_score = float(min_score)
        self.border_frac = float(border_frac)
        self.max_border_ratio = float(max_border_ratio)
        self._mask_dir: Path | None = None
        self.frames_without_scores = 0
        self._lock = threading.Lock()

    def mask_dir(self, scene: Scene | SceneStream) -> Path:
        """The folder holding ``scene``'s mask files (not checked)."""
        if self.root is not None:
            return Path(self.root) / scene.name / self.folder
        scene_root = scene.meta.get("root")
        if scene_root is None:
            raise InputError(
                f"scene {scene.name}: segmenter=precomputed with root=null reads masks from the "
                "scene's own folder, but this scene's loader gives none (scene.meta['root']); "
                "set segmenter.root to the folder holding <scene>/" + self.folder
            )
        return Path(scene_root) / self.folder

    def prepare(self, scene: Scene | SceneStream) -> None:
        """Finds and checks ``scene``'s mask folder."""
        path = self.mask_dir(scene)
        if not path.is_dir():
            raise InputError(
                f"no precomputed 2D mask folder for scene {scene.name}; "
                + _LAYOUT.format(folder=self.folder),
                path=path,
            )
        self._mask_dir = path
        self.frames_without_scores = 0  # the warning below is once per scene

    def __call__(self, frame: Frame) -> Masks2D:
        if self._mask_dir is None:
            raise InputError("PrecomputedSegmenter.prepare(scene) must be called before frames")
        masks = read_masks2d(self._mask_dir, frame.name)
        if not (self._mask_dir / f"{frame.name}.json").is_file():
            with self._lock:
                self.frames_without_scores += 1
                first = self.frames_without_scores == 1
            if first:
                logger.warning(
                    "%s: %s.png has no %s.json score file; its masks (and those of any other "
                    "frame without one) score 1.0",
                    self._mask_dir,
                    frame.name,
                    frame.name,
                )
        height, width = frame.color_size
        got_h, got_w = masks.labels.shape
        if (got_h, got_w) != (height, width):
            raise InputError(
                f"mask image is {got_h}×{got_w} (H×W) but frame {frame.name}'s colour image is "
                f"{height}×{width}; masks must be at the colour image's resolution",
                path=self._mask_dir / f"{frame.name}.png",
            )
        border = self.border_frac > 0
        kept = filter_masks(
            masks,
            min_score=self.min_score,
            border_frac=self.border_frac if border else 0.0,
            max_border_ratio=self.max_border_ratio if border else 1.0,
        )
        return sort_by_score(kept, descending=self.id_order == "descending")

    def cache_key(self) -> str:
        params = {"root": self.root, "folder": self.folder, "min_score": self.min_score}
        if self.border_frac > 0:  # keys of earlier caches stay valid
            params |= {"border_frac": self.border_frac, "max_border_ratio": self.max_border_ratio}
        if self.id_order != "descending":
            params |= {"id_order": self.id_order}
        return format_cache_key(self.name, params)


def check_id_order(id_order: str) -> str:
    """``id_order`` if it is one of ``ID_ORDERS``; else ``InputError`` naming the valid ones."""
    return check("segmenter.id_order", IdOrder, id_order)


class IdOrdered(Segmenter):
    """Another segmenter's masks with their ids renumbered by ascending (or descending) score:
    ``segmenter.id_order`` for sources that have no such setting of their own (a frame cache,
    ``FrameCacheSegmenter``), so a config's id order holds wherever its masks come from.

    Args:
        inner: the segmenter whose masks are renumbered (ids by descending score).
        id_order: ``descending`` (the inner's masks as they are) or ``ascending``.
    """

    def __init__(self, inner: Segmenter, id_order: str = "descending"):
        self.inner = inner
        self.id_order = check_id_order(id_order)
        self.name, self.cacheable, self.threadsafe = inner.name, inner.cacheable, inner.threadsafe

    def prepare(self, scene: Scene | SceneStream) -> None:
        self.inner.prepare(scene)

    def __call__(self, frame: Frame) -> Masks2D:
        return sort_by_score(self.inner(frame), descending=self.id_order == "descending")

    def cache_key(self) -> str:
        key = self.inner.cache_key()
        return key if self.id_order == "descending" else f"{key}+id_order=ascending"


def with_id_order(segmenter: Segmenter, id_order: str) -> Segmenter:
    """``segmenter`` itself for ``descending``, else ``IdOrdered(segmenter, id_order)``."""
    return segmenter if check_id_order(id_order) == "descending" else IdOrdered(segmenter, id_order)


def sort_by_score(masks: Masks2D, descending: bool = True) -> Masks2D:
    """Renumbers mask ids by descending (or ascending) score, stable, keeping every pixel's mask.

    Example:
        >>> m = Masks2D(torch.tensor([[1, 2, 0]], dtype=torch.int32), torch.tensor([0.5, 0.75]))
        >>> out = sort_by_score(m)
        >>> out.labels.tolist(), out.scores.tolist()
        ([[2, 1, 0]], [0.75, 0.5])
        >>> sort_by_score(out, descending=False).labels.tolist()
        [[1, 2, 0]]
    """
    if masks.num_masks < 2:
        return masks
    step = (
        masks.scores[1:] <= masks.scores[:-1]
        if descending
        else masks.scores[1:] >= masks.scores[:-1]
    )
    if bool(step.all()):
        return masks  # already in order: the stable sort is the identity
    order = torch.sort(masks.scores, descending=descending, stable=True).indices  # (M,) old id - 1
    lut = torch.zeros(masks.num_masks + 1, dtype=torch.int32, device=masks.labels.device)
    lut[order + 1] = torch.arange(
        1, masks.num_masks + 1, dtype=torch.int32, device=masks.labels.device
    )
    return Masks2D(labels=lut[masks.labels.long()], scores=masks.scores[order].contiguous())


def read_masks2d(folder: str | Path, frame_name: str) -> Masks2D:
    """Reads ``<folder>/<frame_name>.png`` (+ optional ``.json`` scores) as written by
    ``write_masks2d`` or OV-MAP's CropFormer export; ids keep the file's numbering.

    A score file must hold exactly one score per id up to the image's largest id M (a longer
    one is taken for another frame's), each a finite number in [0, 1]. Without a score file
    every mask scores 1.0.

    Args:
        folder: the scene's mask folder.
        frame_name: the frame's file stem.

    Returns:
        ``Masks2D`` with labels (H, W) int32 0..M and scores (M,) float32.

    Raises:
        InputError: naming the file, for a missing PNG, a colour or multi-channel PNG, negative
            ids, malformed JSON, a score that is not a finite number in [0, 1], or a score
            count other than the image's largest id.
    """
    folder = Path(folder)
    png, scores_path = folder / f"{frame_name}.png", folder / f"{frame_name}.json"
    if not png.is_file():
        raise InputError(
            f"no precomputed mask image for frame {frame_name}; expected "
            f"{folder.name}/{frame_name}.png beside the other frames' masks",
            path=png,
        )
    try:
        with Image.open(png) as image:
            mode = image.mode
            labels = np.array(image) if mode in ("I;16", "I;16L", "I;16B", "I", "L") else None
    except (OSError, ValueError) as exc:  # PIL's UnidentifiedImageError is an OSError
        raise InputError(f"not a readable PNG ({exc})", path=png) from exc
    if labels is None:
        raise InputError(
            f"mask image must be a single-channel label PNG (16-bit, 32-bit or 8-bit grey); "
            f"got PIL mode {mode!r} (a colour or palette image?)",
            path=png,
        )
    if labels.dtype.kind != "u" and labels.size and labels.min() < 0:  # 32-bit "I" images
        raise InputError(f"mask ids must be >= 0; got {labels.min()}", path=png)
    top = int(labels.max()) if labels.size else 0
    if scores_path.is_file():
        scores = _read_scores(scores_path)
        count = int(scores.shape[0])
        if top > count:
            raise InputError(
                f"the mask image {png.name} uses ids up to {top} but its score file has only "
                f"{count} scores",
                path=scores_path,
            )
        if count > top:
            extra = f"score {count} has" if count == top + 1 else f"scores {top + 1}..{count} have"
            raise InputError(
                f"the score file has {count} scores but the mask image {png.name} uses ids only "
                f"up to {top}: {extra} no mask (a score file of another frame?)",
                path=scores_path,
            )
    else:
        scores = torch.ones(top, dtype=torch.float32)
    if top > np.iinfo(np.int32).max:
        raise InputError(f"mask ids must fit in 32 bits; got {top}", path=png)
    return Masks2D(labels=torch.from_numpy(labels.astype(np.int32)), scores=scores)


def _read_scores(path: Path) -> torch.Tensor:
    """(M,) float32 scores of a ``{"scores": [...]}`` file, each a finite number in [0, 1].

    Raises:
        InputError: naming ``path``, for unreadable JSON, another layout, or the first score
            that is not a number in [0, 1] (JSON's ``NaN`` / ``Infinity`` tokens included).
    """
    try:
        # Python's json accepts NaN / Infinity tokens; they become floats and fail the range check.
        data = json.loads(path.read_text(), parse_constant=float)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(
            f'not a readable JSON score file ({exc}); expected {{"scores": [...]}}', path=path
        ) from exc
    scores = data.get("scores") if isinstance(data, dict) else None
    if not isinstance(scores, list):
        raise InputError(
            'score file must hold {"scores": [...]} with one number in [0, 1] per mask id',
            path=path,
        )
    for i, s in enumerate(scores):
        if isinstance(s, bool) or not isinstance(s, int | float):
            raise InputError(
                f"scores must be numbers in [0, 1]; scores[{i}] (mask id {i + 1}) is {s!r}",
                path=path,
            )
        if not (math.isfinite(s) and 0.0 <= s <= 1.0):
            raise InputError(
                f"scores must be finite numbers in [0, 1]; scores[{i}] (mask id {i + 1}) is {s!r}",
                path=path,
            )
    return torch.tensor(scores, dtype=torch.float32).reshape(-1)


def trim_unpainted_ids(masks: Masks2D) -> Masks2D:
    """``masks`` without the trailing ids that cover no pixel (scores cut to the largest id).

    ``Masks2D`` may hold more scores than its largest painted id (a low-scored mask painted
    over entirely by others); such trailing ids carry nothing, and the score file format has
    no room for them. Ids inside 1..max keep their scores, with or without pixels.

    Example:
        >>> m = Masks2D(torch.tensor([[1, 0]], dtype=torch.int32), torch.tensor([0.75, 0.5]))
        >>> trim_unpainted_ids(m).scores.tolist()
        [0.75]
    """
    top = int(masks.labels.max()) if masks.labels.numel() else 0
    if top == masks.num_masks:
        return masks
    return Masks2D(labels=masks.labels, scores=masks.scores[:top].contiguous())


def write_masks2d(folder: str | Path, frame_name: str, masks: Masks2D) -> Path:
    """Writes ``masks`` as ``<folder>/<frame_name>.png`` (16-bit labels) and ``.json`` (scores),
    each atomically, the JSON first so a PNG is never seen without its scores.

    Scores are stored only up to the largest id present in the label image: trailing ids with
    no pixel carry nothing (``trim_unpainted_ids``), and ``read_masks2d`` refuses a score file
    longer than its image's ids. Reading the files back gives ``trim_unpainted_ids(masks)``.

    Args:
        folder: the scene's mask folder (created when missing).
        frame_name: the frame's file stem.
        masks: labels (H, W) int32 0..M (M <= 65535) and scores (M,) float32; the stored
            scores (ids 1..M) must be finite and in [0, 1].

    Returns:
        The PNG's path.

    Raises:
        InputError: for ids above 65535 or a stored score outside [0, 1] (files the reader
            would refuse are never written).
    """
    if not isinstance(masks, Masks2D):
        raise InputError(f"write_masks2d expects Masks2D; got {type(masks).__name__}")
    masks = trim_unpainted_ids(masks)
    if masks.num_masks > _MAX_ID:
        raise InputError(f"a 16-bit mask PNG holds at most {_MAX_ID} masks; got {masks.num_masks}")
    bad = ~((masks.scores >= 0) & (masks.scores <= 1))  # (M,) NaN fails both comparisons
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0])
        raise InputError(
            f"scores must be finite numbers in [0, 1] to be written; scores[{i}] (mask id "
            f"{i + 1}) of frame {frame_name} is {float(masks.scores[i])}"
        )
    folder = Path(folder)
    write_json_atomic(folder / f"{frame_name}.json", {"scores": masks.scores.cpu().tolist()})
    png = folder / f"{frame_name}.png"
    image = Image.fromarray(masks.labels.cpu().numpy().astype(np.uint16))  # mode I;16
    with atomic_path(png) as tmp:
        image.save(tmp, format="PNG")
    return png
