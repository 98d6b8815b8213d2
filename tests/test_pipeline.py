"""The OV-MAP pipeline end to end on the tiny synthetic scene, and its handling of bad inputs."""

import dataclasses
import logging

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from eval import evaluate, get_benchmark
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, ListFrameSource, Masks2D
from ovmap.errors import InputError
from ovmap.job import eval_scene_of
from ovmap.segment2d.base import Segmenter
from ovmap.synthetic import make_synthetic_scene

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # the framework's default pipeline (projection lift, OR 0.3, DBSCAN post-processing)
        return compose("config", ["dataset.preset=tiny", *overrides])


@pytest.fixture(scope="module")
def tiny_scene():
    return make_synthetic_scene("tiny", seed=0)


def _score(cfg, scene, segmenter=None):
    pipeline = instantiate(cfg.pipeline)
    segmenter = segmenter or instantiate(cfg.segmenter)
    imap = pipeline.run(scene, segmenter)
    result = evaluate(
        [eval_scene_of(imap, scene.gt.instance_ids, True)], get_benchmark("class_agnostic")
    )
    return imap, result.summary()


@pytest.mark.slow
def test_perfect_masks_give_high_ap50(tiny_scene):
    imap, summary = _score(_cfg("segmenter.noise=0"), tiny_scene)
    assert summary["ap50"] >= 0.9, summary
    assert set(imap.provenance["stage_seconds"]) >= {
        "superpoints",
        "depth",
        "lift",
        "merge",
        "vote",
    }


@pytest.mark.slow
def test_same_config_and_seed_give_identical_maps(tiny_scene):
    cfg = _cfg()
    a, _ = _score(cfg, tiny_scene)
    b, _ = _score(cfg, tiny_scene)
    assert torch.equal(a.point_instance, b.point_instance)
    assert torch.equal(a.scores, b.scores) and torch.equal(a.best_view, b.best_view)
    assert a.num_instances > 5


@pytest.mark.slow
def test_ovmap_beats_frame_baseline_on_noisy_masks(tiny_scene):
    _, ovmap = _score(_cfg(), tiny_scene)
    _, baseline = _score(_cfg("experiment=frame_baseline"), tiny_scene)
    assert ovmap["ap50"] > baseline["ap50"]


class _DropMasks(Segmenter):
    """Wraps a segmenter and returns no masks for some frames."""

    name = "drop"

    def __init__(self, inner, empty_frames):
        self.inner, self.empty = inner, set(empty_frames)

    def __call__(self, frame: Frame) -> Masks2D:
        if frame.index in self.empty:
            h, w = frame.rgb.shape[:2]
            return Masks2D(torch.zeros(h, w, dtype=torch.int32), torch.zeros(0))
        return self.inner(frame)

    def prepare(self, scene) -> None:
        self.inner.prepare(scene)

    def cache_key(self) -> str:
        return f"drop({self.inner.cache_key()},{sorted(self.empty)})"


class _ZeroDepth:
    """A frame source whose listed frames have no valid depth."""

    def __init__(self, frames, zero):
        self.frames, self.zero = frames, set(zero)

    def __call__(self, i):
        f = self.frames[i]
        return dataclasses.replace(f, depth=torch.zeros_like(f.depth)) if i in self.zero else f


@pytest.mark.slow
def test_frames_without_masks_or_depth_are_skipped(tiny_scene, caplog):
    cfg = _cfg("segmenter.noise=0")
    n = len(tiny_scene.frames)
    frames = ListFrameSource(length=n, make=_ZeroDepth(tiny_scene.frames, {1, 4}))
    scene = dataclasses.replace(tiny_scene, frames=frames)
    segmenter = _DropMasks(instantiate(cfg.segmenter), {2})
    with caplog.at_level(logging.WARNING):
        imap, summary = _score(cfg, scene, segmenter)
    assert "skipped 2 frame(s) with no valid depth" in caplog.text
    assert imap.num_instances > 5 and summary["ap25"] > 0.5


def test_all_frames_without_depth_is_an_error(tiny_scene):
    frames = ListFrameSource(length=3, make=_ZeroDepth(tiny_scene.frames, {0, 1, 2}))
    scene = dataclasses.replace(tiny_scene, frames=frames)
    cfg = _cfg()
    with pytest.raises(InputError, match="none of its 3 frames has valid depth"):
        instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))


def test_empty_cloud_and_bare_cloud_errors(tiny_scene):
    with pytest.raises(InputError, match="empty"):
        dataclasses.replace(
            tiny_scene,
            points=torch.zeros(0, 3),
            colors=torch.zeros(0, 3, dtype=torch.uint8),
            faces=None,
            gt=None,
        )
    bare = dataclasses.replace(tiny_scene, faces=None)
    cfg = _cfg()
    with pytest.raises(InputError, match="needs a mesh with faces"):
        instantiate(cfg.pipeline).run(bare, instantiate(cfg.segmenter))


class _Recording(Segmenter):
    """Masks of one square per frame; records which thread segmented each frame."""

    name = "recording"

    def __init__(self, threadsafe: bool, fail_at: str | None = None):
        self.threadsafe = threadsafe
        self.fail_at = fail_at
        self.threads: dict[str, str] = {}

    def __call__(self, frame):
        import threading

        self.threads[frame.name] = threading.current_thread().name
        if frame.name == self.fail_at:
            raise InputError(f"bad masks of frame {frame.name}")
        h, w = frame.color_size
        labels = torch.zeros(h, w, dtype=torch.int32)
        labels[: h // 2, : w // 2] = 1
        return Masks2D(labels, torch.ones(1))

    def cache_key(self):
        return "recording"


class _FileLikeSource(ListFrameSource):
    """Held frames whose colour is lazy (as the file loaders give it), loaded in any thread."""

    threadsafe_load = True

    def __init__(self, frames, loads):
        super().__init__(frames)
        self.loads = loads

    def load(self, i):
        import threading

        from ovmap.data.types import LazyImage

        self.loads.append((i, threading.current_thread().name))
        f = super().load(i)
        rgb = f.rgb
        return dataclasses.replace(f, rgb=LazyImage(tuple(rgb.shape[:2]), lambda: rgb))


@pytest.mark.parametrize("threadsafe", [True, False])
def test_frames_are_read_ahead_in_order(tiny_scene, threadsafe):
    """Thread-safe sources are read by the read-ahead threads (and thread-safe segmenters run
    there too; others in the caller's thread); batches come out in frame order, colour is never
    decoded, and an error comes out at the frame that raised it."""
    from ovmap.pipeline import iter_frame_batches

    held = [tiny_scene.frames[i] for i in range(12)]
    loads: list = []
    scene = dataclasses.replace(tiny_scene, frames=_FileLikeSource(held, loads))
    seg = _Recording(threadsafe)
    batches = list(iter_frame_batches(scene, seg, batch_size=5))
    names = [f.name for frames, _ in batches for f in frames]
    assert names == [f.name for f in held] and [len(b[0]) for b in batches] == [5, 5, 2]
    assert all(f.color_is_lazy for frames, _ in batches for f in frames)
    assert {t for _, t in loads} <= {f"ovmap-read_{i}" for i in range(2)}
    on_reader = {t.startswith("ovmap-read") for t in seg.threads.values()}
    assert on_reader == {threadsafe}
    seg = _Recording(threadsafe, fail_at=held[7].name)
    got = []
    with pytest.raises(InputError, match=f"bad masks of frame {held[7].name}"):
        for frames, _ in iter_frame_batches(scene, seg, batch_size=5):
            got += [f.name for f in frames]
    assert got == [f.name for f in held[:5]]  # the first batch came out, the second did not
    serial = list(iter_frame_batches(scene, _Recording(threadsafe), batch_size=5, workers=0))
    for (fa, ma), (fb, mb) in zip(batches, serial, strict=True):
        assert [f.name for f in fa] == [f.name for f in fb]
        assert all(torch.equal(x.labels, y.labels) for x, y in zip(ma, mb, strict=True))


def test_lazy_colour_moves_with_the_frame():
    from ovmap.data.types import LazyImage

    decoded = []

    def load():
        decoded.append(1)
        return torch.full((4, 6, 3), 7, dtype=torch.uint8)

    f = Frame(
        LazyImage((4, 6), load), torch.ones(2, 3), torch.eye(3), torch.eye(4), 0, rgb_K=torch.eye(3)
    )
    g = f.to("meta")
    assert g.color_is_lazy and g.color_size == (4, 6) and not decoded
    assert g.rgb.device.type == "meta" and decoded == [1]
    with pytest.raises(InputError, match="header said"):
        _ = Frame(
            LazyImage((5, 6), load),
            torch.ones(2, 3),
            torch.eye(3),
            torch.eye(4),
            0,
            rgb_K=torch.eye(3),
        ).rgb


@pytest.mark.parametrize(
    "overrides",
    [[], ["experiment=baseline_sam3d"], ["experiment=frame_baseline"]],
    ids=["ovmap", "sam3d", "frame_baseline"],
)
def test_run_is_the_builder_driven_over_the_batches(tiny_scene, overrides):
    # consistency: run() and a caller's own loop over start / step / finish give one map
    from ovmap.pipeline import drive, iter_frame_batches

    cfg = _cfg(*overrides)
    want = instantiate(cfg.pipeline).run(tiny_scene, instantiate(cfg.segmenter))
    pipeline, segmenter = instantiate(cfg.pipeline), instantiate(cfg.segmenter)
    builder = pipeline.start(tiny_scene)
    for frames, masks in iter_frame_batches(tiny_scene, segmenter, 3, device=builder.device):
        builder.step(frames, masks)
    got = builder.finish()
    assert torch.equal(got.point_instance, want.point_instance)
    assert torch.equal(got.scores, want.scores) and torch.equal(got.best_view, want.best_view)
    assert set(got.provenance) == set(want.provenance)
    assert set(got.provenance["stage_seconds"]) <= set(want.provenance["stage_seconds"]) | {
        "load+segment"
    }
    again = drive(pipeline.start(tiny_scene), iter_frame_batches(tiny_scene, segmenter, 8))
    assert torch.equal(again.point_instance, want.point_instance)


def test_builder_current_is_the_map_of_the_frames_so_far(tiny_scene):
    # consistency: OVMapBuilder.current() after k frames is the finished map of those k frames
    cfg = _cfg()
    pipeline, segmenter = instantiate(cfg.pipeline), instantiate(cfg.segmenter)
    first = dataclasses.replace(
        tiny_scene, frames=ListFrameSource([tiny_scene.frames[i] for i in range(3)])
    )
    want = pipeline.run(first, segmenter)
    builder = pipeline.start(tiny_scene)
    segmenter.prepare(tiny_scene)
    frames = [tiny_scene.frames[i] for i in range(3)]
    builder.step(frames, [segmenter(f) for f in frames])
    now = builder.current()
    assert torch.equal(now.point_instance, want.point_instance)
    assert torch.equal(now.scores, want.scores)
    assert pipeline.trace is not None and pipeline.trace.post.point_instance is now.point_instance
    frames = [tiny_scene.frames[i] for i in range(3, len(tiny_scene.frames))]
    builder.step(frames, [segmenter(f) for f in frames])
    full = instantiate(cfg.pipeline).run(tiny_scene, instantiate(cfg.segmenter))
    assert torch.equal(builder.finish().point_instance, full.point_instance)


def test_builder_without_a_scene_needs_the_points(tiny_scene):
    pipeline = instantiate(_cfg().pipeline)
    builder = pipeline.start(None)
    with pytest.raises(InputError, match="needs the points"):
        builder.step([], [])
    with pytest.raises(InputError, match="assemble"):
        builder.current()
    with pytest.raises(InputError, match="assemble"):
        builder.finish()
