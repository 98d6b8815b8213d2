"""Class-agnostic 2D masks per frame: the segmenter interface, mask sources and mask filters.

The simulated segmenter of the synthetic benchmark lives in ``ovmap.synthetic``."""

from ovmap.segment2d.base import Segmenter, format_cache_key
from ovmap.segment2d.filters import border_band, filter_masks
from ovmap.segment2d.precomputed import (
    IdOrdered,
    PrecomputedSegmenter,
    read_masks2d,
    sort_by_score,
    with_id_order,
    write_masks2d,
)

__all__ = [
    "IdOrdered",
    "PrecomputedSegmenter",
    "Segmenter",
    "border_band",
    "filter_masks",
    "format_cache_key",
    "read_masks2d",
    "sort_by_score",
    "with_id_order",
    "write_masks2d",
]
