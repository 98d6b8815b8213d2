"""A SAM-family automatic mask generator as a class-agnostic 2D segmenter (`segmenter=sam`).

Uses the `segment-anything` package's ``SamAutomaticMaskGenerator`` and applies the OV-MAP
reference code's filters (masks scoring < 0.7 dropped, masks with > 70 % of their area inside a
2 % image border dropped), painting the rest into a label image (higher score wins where masks
overlap). The model is built lazily from a local checkpoint; nothing is downloaded.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter, format_cache_key
from ovmap.segment2d.filters import filter_masks
from ovmap.segment2d.precomputed import BorderFrac, IdOrder, check_id_order, sort_by_score
from ovmap.utils.device import resolve_device
from ovmap.utils.extras import require
from ovmap.utils.params import Fraction, Range, check, checked, choices

ModelType = Literal["vit_h", "vit_l", "vit_b"]
MODEL_TYPES = choices(ModelType)


def check_sam_args(
    model_type: str, checkpoint: str | None, random_weights: bool, key: str = "segmenter"
) -> None:
    """Raises ``InputError`` for an unknown model type (named ``<key>.model_type``) or a
    missing local checkpoint."""
    check(f"{key}.model_type", ModelType, model_type)
    if checkpoint is None and not random_weights:
        raise InputError(
            "SAM needs a local checkpoint: set checkpoint=/path/sam_vit_h_4b8939.pth "
            "(from the segment-anything release)"
        )
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise InputError("SAM checkpoint not found", path=checkpoint)


def load_sam_model(model_type: str, checkpoint: str | None, device: str = "cpu"):
    """The segment-anything ``Sam`` model from a local checkpoint (None = random weights, for
    tests), on ``device`` in eval mode. Nothing is downloaded."""
    sam_model_registry = require("segment_anything", "segmenter=sam").sam_model_registry
    sam = sam_model_registry[model_type](checkpoint=checkpoint)
    return sam.to(resolve_device(device)).eval()


def masks_from_records(
    records: Sequence[dict],
    image_size: tuple[int, int],
    min_score: float = 0.7,
    border_frac: float = 0.02,
    max_border_ratio: float = 0.7,
    id_order: str = "descending",
) -> Masks2D:
    """Turns SAM's mask records into filtered ``Masks2D`` (ids by descending score, or
    ascending with ``id_order="ascending"``).

    SAM's ``predicted_iou`` is a regression output that can exceed 1; after filtering and
    ordering, scores are clamped into [0, 1], the range a mask score file holds (so the masks
    round-trip through ``cache_dir``).

    Args:
        records: dicts with ``segmentation`` (H, W) bool and ``predicted_iou`` (the score).
        image_size: (H, W) of the image (used when there are no records).
        min_score, border_frac, max_border_ratio: the reference code's filters.
        id_order: ``descending`` or ``ascending`` score order of the ids.

    Example:
        >>> seg = np.zeros((10, 10), bool); seg[3:7, 3:7] = True
        >>> m = masks_from_records([{"segmentation": seg, "predicted_iou": 0.9},
        ...                         {"segmentation": seg, "predicted_iou": 0.5}], (10, 10))
        >>> m.num_masks, int((m.labels == 1).sum())
        (1, 16)
    """
    h, w = image_size
    if not records:
        return Masks2D(torch.zeros(h, w, dtype=torch.int32), torch.zeros(0))
    binary = torch.from_numpy(np.stack([np.asarray(r["segmentation"], bool) for r in records]))
    if tuple(binary.shape[1:]) != (h, w):
        raise InputError(f"SAM masks are {tuple(binary.shape[1:])}, the image is {(h, w)}")
    scores = torch.tensor([float(r["predicted_iou"]) for r in records], dtype=torch.float32)
    painted = Masks2D.from_binary(binary, scores)
    kept = filter_masks(painted, min_score, border_frac, max_border_ratio)
    kept = sort_by_score(kept, descending=check_id_order(id_order) == "descending")
    return Masks2D(kept.labels, kept.scores.clamp(0.0, 1.0))


class SamSegmenter(Segmenter):
    """Class-agnostic masks from SAM's automatic mask generator.

    Args:
        model_type: ``vit_h``, ``vit_l`` or ``vit_b``.
        checkpoint: local SAM checkpoint (e.g. ``sam_vit_h_4b8939.pth``); required unless
            ``random_weights`` (tests only).
        points_per_side, points_per_batch, pred_iou_thresh, stability_score_thresh: SAM's own
            generator settings.
        min_score, border_frac, max_border_ratio: the reference code's filters.
        device: where the model runs (``cpu``, ``cuda``, ``cuda:<i>`` or ``auto``).
        random_weights: build the model without a checkpoint (for tests).
        id_order: ``descending`` (default) or ``ascending`` score order of the mask ids (the
            released OV-MAP code numbers CropFormer's masks by ascending score; its SAM path
            numbers them in the generator's reversed output order, which is not offered).
    """

    name = "sam"

    @checked("segmenter")
    def __init__(
        self,
        model_type: ModelType = "vit_h",
        checkpoint: str | None = None,
        points_per_side: Annotated[int, Range(ge=1)] = 32,
        points_per_batch: Annotated[int, Range(ge=1)] = 64,
        pred_iou_thresh: Fraction = 0.88,
        stability_score_thresh: Fraction = 0.95,
        min_score: Annotated[float, Range(finite=True)] = 0.7,
        border_frac: BorderFrac = 0.02,
        max_border_ratio: Fraction = 0.7,
        device: str = "cpu",
        random_weights: bool = False,
        id_order: IdOrder = "descending",
    ):
        if model_type in MODEL_TYPES and checkpoint is None and not random_weights:
            raise InputError(
                "segmenter=sam needs a local checkpoint: set segmenter.checkpoint="
                "/path/sam_vit_h_4b8939.pth (from the segment-anything release)"
            )
        check_sam_args(model_type, checkpoint, random_weights)
        self.model_type, self.checkpoint, self.device = model_type, checkpoint, device
        self.generator_args = dict(
            points_per_side=points_per_side,
            points_per_batch=points_per_batch,
            pred_iou_thresh=pred_iou_thresh,
            stability_score_thresh=stability_score_thresh,
        )
        self.filters = dict(
            min_score=min_score, border_frac=border_frac, max_border_ratio=max_border_ratio
        )
        if id_order != "descending":  # the default keeps earlier cache keys
            self.filters["id_order"] = id_order
        self._generator = None

    def _load(self):
        if self._generator is None:
            generator = require("segment_anything", "segmenter=sam").SamAutomaticMaskGenerator
            sam = load_sam_model(self.model_type, self.checkpoint, self.device)
            self._generator = generator(sam, **self.generator_args)
        return self._generator

    def __call__(self, frame: Frame) -> Masks2D:
        rgb = frame.rgb.cpu().numpy()
        with torch.no_grad():
            records = self._load().generate(rgb)
        return masks_from_records(records, rgb.shape[:2], **self.filters)

    def cache_key(self) -> str:
        return format_cache_key(
            self.name,
            {
                "model_type": self.model_type,
                "checkpoint": self.checkpoint,
                **self.generator_args,
                **self.filters,
            },
        )
