"""The caches around stages (masks, synthetic depth): a second pass reads exactly what the first
computed, keyed by config; the layout is the one caches were written in before."""

import hashlib
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ovmap.caches import (
    KEY_FILE,
    CachingDepth,
    CachingSegmenter,
    cache_depth_of,
    cached_segmenter,
    depth_file_stem,
)
from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.segment2d import PrecomputedSegmenter, Segmenter
from ovmap.stages.depth import DepthStage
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


# ----- synthetic depth ---------------------------------------------------------------------------
def test_depth_cache_round_trip_and_key(tmp_path, monkeypatch):
    scene = make_synthetic_scene("tiny", seed=0)
    frames = [scene.frames[i] for i in range(3)]
    first = CachingDepth(DepthStage("synthetic"), tmp_path)
    first.prepare(scene)
    a = first(scene.points, frames)
    assert (first.misses, first.hits) == (3, 0)
    plain = DepthStage("synthetic")
    plain.prepare(scene)
    assert torch.equal(a, plain(scene.points, frames))  # a miss returns the render
    files = sorted(tmp_path.rglob("*.npy"))
    assert len(files) == 3

    again = CachingDepth(DepthStage("synthetic"), tmp_path)
    again.prepare(scene)
    monkeypatch.setattr(
        again.inner, "synthetic", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered"))
    )
    assert torch.equal(again(scene.points, frames), a)
    assert (again.misses, again.hits) == (0, 3)

    other = CachingDepth(DepthStage("synthetic", splat_scale=1.5), tmp_path)
    other.prepare(scene)
    other(scene.points, frames[:1])
    assert len(sorted(tmp_path.rglob("*.npy"))) == 4  # another setting, another folder
    sup = CachingDepth(DepthStage("supplemented"), tmp_path)
    sup.prepare(scene)
    raw = torch.stack([f.depth for f in frames])
    expected = torch.where((raw == 0) | (a == 0), a, raw)
    assert torch.equal(sup(scene.points, frames), expected)  # shares the synthetic cache
    assert (sup.misses, sup.hits) == (0, 3)


def test_depth_rule_does_not_change_the_cache_key(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0, frames=2)
    folders = []
    for rule in ("paper", "fill_holes"):
        stage = CachingDepth(DepthStage("supplemented", rule=rule), tmp_path)
        stage.prepare(scene)
        folders.append(stage.folder)
    assert folders[0] == folders[1] and folders[0] is not None


def test_depth_cache_layout_is_the_one_written_before(tmp_path):
    """A cache written before the cache became a wrapper (no ``cache_key.txt``) still hits with
    the splat that wrote it (``backend=torch``): the folder and file names are computed here as
    the depth stage used to compute them. The numba kernel's renders go to another folder."""
    scene = make_synthetic_scene("tiny", seed=0, frames=1)
    frame = scene.frames[0]
    numba = CachingDepth(DepthStage("synthetic"), tmp_path)
    numba.prepare(scene)
    stage = DepthStage("synthetic", backend="torch")
    stage.prepare(scene)
    h = hashlib.sha1(scene.points.numpy().tobytes())
    h.update(repr((stage._spacing, 1.0, True, True, 64)).encode())
    folder = tmp_path / scene.name / f"depth-{h.hexdigest()[:12]}"
    cam = torch.cat([frame.K.reshape(-1), frame.cam_to_world.reshape(-1)]).double().numpy()
    stem = f"{frame.name}-{hashlib.sha1(cam.tobytes()).hexdigest()[:8]}-{frame.image_size[0]}x{frame.image_size[1]}"
    old = np.full(frame.image_size, 7.0, dtype=np.float32)  # not a render: only a hit gives it
    folder.mkdir(parents=True)
    np.save(folder / f"{stem}.npy", old)

    cached = CachingDepth(stage, tmp_path)
    cached.prepare(scene)
    assert cached.folder == folder and depth_file_stem(frame) == stem
    assert torch.equal(cached(scene.points, [frame])[0], torch.from_numpy(old))
    assert (cached.misses, cached.hits) == (0, 1)
    assert "(spacing, splat_scale, close, normals, max_radius_px" in (folder / KEY_FILE).read_text()
    assert numba.folder != folder and "numba-f64" in (numba.folder / KEY_FILE).read_text()


def test_depth_cache_leaves_raw_depth_and_other_clouds_alone(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0, frames=2)
    frames = list(scene.frames)
    raw = CachingDepth(DepthStage("raw"), tmp_path)
    raw.prepare(scene)
    assert raw.folder is None
    assert torch.equal(raw(scene.points, frames), torch.stack([f.depth for f in frames]))
    syn = CachingDepth(DepthStage("synthetic"), tmp_path)
    syn.prepare(scene)
    moved = scene.points + 0.01  # not the prepared cloud: rendered, not cached
    assert torch.equal(syn(moved, frames), DepthStage("synthetic")(moved, frames))
    assert (syn.misses, syn.hits) == (0, 0) and not list(tmp_path.rglob("*.npy"))
    with pytest.raises(InputError, match="at least one frame"):  # the stage's own checks
        syn(scene.points, [])


# ----- where the job switches them on --------------------------------------------------------------
def test_cached_segmenter_wraps_only_what_is_worth_caching(tmp_path):
    seg = SimulatedSegmenter(seed=1)
    assert cached_segmenter(seg, None) is seg
    wrapped = cached_segmenter(seg, tmp_path)
    assert isinstance(wrapped, CachingSegmenter) and wrapped.inner is seg
    files = PrecomputedSegmenter(tmp_path)  # masks already on disk
    assert cached_segmenter(files, tmp_path) is files


def test_cache_depth_of_wraps_the_pipelines_depth_stage(tmp_path):
    on = SimpleNamespace(depth=DepthStage("supplemented", cache_dir=str(tmp_path)))
    stage = on.depth
    assert cache_depth_of(on) is on
    assert isinstance(on.depth, CachingDepth) and on.depth.inner is stage
    assert on.depth.cache_dir == tmp_path and on.depth.mode == "supplemented"
    off = SimpleNamespace(depth=DepthStage("synthetic"))  # depth.cache_dir: null
    raw = SimpleNamespace(depth=DepthStage("raw", cache_dir=str(tmp_path)))  # never rendered
    baseline = SimpleNamespace(lift=object())  # the frame baseline has no depth stage
    for pipeline in (off, raw):
        assert isinstance(cache_depth_of(pipeline).depth, DepthStage)
    assert cache_depth_of(baseline) is baseline
