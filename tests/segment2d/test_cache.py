"""The mask cache: a second pass reads exactly what the first computed, keyed by config."""

import torch

from ovmap.data.synthetic import make_synthetic_scene
from ovmap.segment2d import SimulatedSegmenter
from ovmap.segment2d.cache import CachingSegmenter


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
