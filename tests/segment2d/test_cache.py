"""The mask cache: a second pass reads exactly what the first computed, keyed by config."""

import pytest
import torch

from ovmap.data.types import Frame, Masks2D
from ovmap.segment2d import Segmenter
from ovmap.segment2d.cache import CachingSegmenter
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene


def test_cache_round_trip_and_key(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0)
    frames = [scene.frames[i] for i in range(3)]
    seg = CachingSegmenter(SimulatedSegmenter(seed=1), tmp_path)
    seg.prepare(scene)
    first = [seg(f) for f in frames]
    assert (seg.misses, seg.hits) == (3, 0)
    again = CachingSegmenter(SimulatedSegmenter(seed=1), tmp_path)
    again.prepare(scene)
    second = [again(f) for f in frames]
    assert (again.misses, again.hits) == (0, 3)
    for a, b in zip(first, second):
        assert torch.equal(a.labels, b.labels) and torch.allclose(a.scores, b.scores)
    other = CachingSegmenter(SimulatedSegmenter(seed=2), tmp_path)  # another config, another key
    other.prepare(scene)
    other(frames[0])
    assert other.misses == 1 and other.key != seg.key


class _PaintedOverSegmenter(Segmenter):
    """Two masks, the second (lower-scored) painted over entirely: a trailing id with no pixel."""

    def __call__(self, frame: Frame) -> Masks2D:
        h, w = frame.rgb.shape[:2]
        binary = torch.zeros(2, h, w, dtype=torch.bool)
        binary[0, : h // 2] = True
        binary[1, : h // 4] = True
        return Masks2D.from_binary(binary, torch.tensor([0.9, 0.4]))

    def cache_key(self) -> str:
        return "painted-over"


def test_a_miss_returns_what_a_later_hit_reads(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0)
    frame = scene.frames[0]
    assert _PaintedOverSegmenter()(frame).num_masks == 2
    first = CachingSegmenter(_PaintedOverSegmenter(), tmp_path)
    first.prepare(scene)
    miss = first(frame)
    resumed = CachingSegmenter(_PaintedOverSegmenter(), tmp_path)
    resumed.prepare(scene)
    hit = resumed(frame)
    assert (first.misses, resumed.hits) == (1, 1)
    assert torch.equal(miss.labels, hit.labels) and torch.equal(miss.scores, hit.scores)
    assert miss.scores.tolist() == [pytest.approx(0.9)]
