"""2D masks computed elsewhere (e.g. CropFormer), read from per-frame label PNGs (`segmenter=precomputed`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter, format_cache_key
from ovmap.segment2d.filters import filter_masks
from ovmap.utils.io import atomic_path, write_json_atomic

_LAYOUT = (
    "masks are expected as <scene folder>/{folder}/<frame stem>.png (a 16- or 8-bit "
    "single-channel label image, 0 = no mask, 1..M = masks) with an optional "
    '<frame stem>.json {{"scores": [...]}} (index i ↔ id i+1)'
)
_MAX_ID = 65535  # a 16-bit PNG holds ids up to this


class PrecomputedSegmenter(Segmenter):
    """Reads each frame's masks from ``<root>/<scene>/<folder>/<frame.name>.png``.

    The PNG is a single-channel label image (16-bit ``I;16``, 32-bit ``I`` or 8-bit ``L``),
    0 = no mask, 1..M = masks, painted like OV-MAP's CropFormer export (where masks overlap the
    higher score wins). An optional ``<frame.name>.json`` ``{"scores": [...]}`` gives mask i+1
    score ``scores[i]``; without it every mask scores 1.0 and M is the largest id in the image.
    Masks scoring below ``min_score`` are dropped, and ids are renumbered 1..M' by descending
    score (stable: ties keep file order); every pixel keeps its mask.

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
    """

    name = "precomputed"
    cacheable = False  # the masks are files already

    def __init__(
        self,
        root: str | None = None,
        folder: str = "masks2d",
        min_score: float = 0.0,
        border_frac: float = 0.0,
        max_border_ratio: float = 0.7,
    ):
        if not folder or Path(folder).is_absolute():
            raise InputError(f"folder must be a relative sub-folder name; got {folder!r}")
        if not math.isfinite(min_score):
            raise InputError(f"min_score must be a finite number; got {min_score}")
        self.root = None if root is None else str(root)
        self.folder = str(folder)
        self.min_score = float(min_score)
        if not 0.0 <= border_frac <= 0.5 or not 0.0 <= max_border_ratio <= 1.0:
            raise InputError(
                "segmenter.border_frac must be in [0, 0.5] and max_border_ratio in [0, 1]; got "
                f"{border_frac} and {max_border_ratio}"
            )
        self.border_frac = float(border_frac)
        self.max_border_ratio = float(max_border_ratio)
        self._mask_dir: Path | None = None

    def mask_dir(self, scene: Scene) -> Path:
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

    def prepare(self, scene: Scene) -> None:
        """Finds and checks ``scene``'s mask folder."""
        path = self.mask_dir(scene)
        if not path.is_dir():
            raise InputError(
                f"no precomputed 2D mask folder for scene {scene.name}; "
                + _LAYOUT.format(folder=self.folder),
                path=path,
            )
        self._mask_dir = path

    def __call__(self, frame: Frame) -> Masks2D:
        if self._mask_dir is None:
            raise InputError("PrecomputedSegmenter.prepare(scene) must be called before frames")
        masks = read_masks2d(self._mask_dir, frame.name)
        height, width = (int(s) for s in frame.rgb.shape[:2])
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
        return sort_by_score(kept)

    def cache_key(self) -> str:
        params = {"root": self.root, "folder": self.folder, "min_score": self.min_score}
        if self.border_frac > 0:  # keys of earlier caches stay valid
            params |= {"border_frac": self.border_frac, "max_border_ratio": self.max_border_ratio}
        return format_cache_key(self.name, params)


def sort_by_score(masks: Masks2D) -> Masks2D:
    """Renumbers mask ids by descending score (stable), keeping every pixel's mask.

    Example:
        >>> m = Masks2D(torch.tensor([[1, 2, 0]], dtype=torch.int32), torch.tensor([0.5, 0.75]))
        >>> out = sort_by_score(m)
        >>> out.labels.tolist(), out.scores.tolist()
        ([[2, 1, 0]], [0.75, 0.5])
    """
    order = torch.sort(masks.scores, descending=True, stable=True).indices  # (M,) old id - 1
    lut = torch.zeros(masks.num_masks + 1, dtype=torch.int32, device=masks.labels.device)
    lut[order + 1] = torch.arange(
        1, masks.num_masks + 1, dtype=torch.int32, device=masks.labels.device
    )
    return Masks2D(labels=lut[masks.labels.long()], scores=masks.scores[order].contiguous())


def read_masks2d(folder: str | Path, frame_name: str) -> Masks2D:
    """Reads ``<folder>/<frame_name>.png`` (+ optional ``.json`` scores) as written by
    ``write_masks2d`` or OV-MAP's CropFormer export; ids keep the file's numbering.

    Returns:
        ``Masks2D`` with labels (H, W) int32 0..M and scores (M,) float32.

    Raises:
        InputError: naming the file, for a missing PNG, a colour or multi-channel PNG, negative
            ids, malformed JSON, or more ids in the image than scores in the JSON.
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
    labels = labels.astype(np.int64)  # (H, W)
    if labels.size and labels.min() < 0:
        raise InputError(f"mask ids must be >= 0; got {labels.min()}", path=png)
    top = int(labels.max()) if labels.size else 0
    if scores_path.is_file():
        scores = _read_scores(scores_path)
        if top > scores.shape[0]:
            raise InputError(
                f"the mask image uses ids up to {top} but its score file has only "
                f"{scores.shape[0]} scores",
                path=scores_path,
            )
    else:
        scores = torch.ones(top, dtype=torch.float32)
    return Masks2D(labels=torch.from_numpy(labels.astype(np.int32)), scores=scores)


def _read_scores(path: Path) -> torch.Tensor:
    """(M,) float32 scores of a ``{"scores": [...]}`` file."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(
            f'not a readable JSON score file ({exc}); expected {{"scores": [...]}}', path=path
        ) from exc
    scores = data.get("scores") if isinstance(data, dict) else None
    ok = isinstance(scores, list) and all(
        isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) for s in scores
    )
    if not ok:
        raise InputError(
            'score file must hold {"scores": [...]} with one finite number per mask id',
            path=path,
        )
    return torch.tensor(scores, dtype=torch.float32).reshape(-1)


def write_masks2d(folder: str | Path, frame_name: str, masks: Masks2D) -> Path:
    """Writes ``masks`` as ``<folder>/<frame_name>.png`` (16-bit labels) and ``.json`` (scores),
    each atomically, the JSON first so a PNG is never seen without its scores.

    Args:
        folder: the scene's mask folder (created when missing).
        frame_name: the frame's file stem.
        masks: labels (H, W) int32 0..M (M <= 65535) and scores (M,) float32.

    Returns:
        The PNG's path.
    """
    if not isinstance(masks, Masks2D):
        raise InputError(f"write_masks2d expects Masks2D; got {type(masks).__name__}")
    if masks.num_masks > _MAX_ID:
        raise InputError(f"a 16-bit mask PNG holds at most {_MAX_ID} masks; got {masks.num_masks}")
    folder = Path(folder)
    write_json_atomic(folder / f"{frame_name}.json", {"scores": masks.scores.cpu().tolist()})
    png = folder / f"{frame_name}.png"
    image = Image.fromarray(masks.labels.cpu().numpy().astype(np.uint16))  # mode I;16
    with atomic_path(png) as tmp:
        image.save(tmp, format="PNG")
    return png
