"""LiveMapper (issue 14, prior-cloud mode): frames one at a time give the offline map exactly."""

import dataclasses

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.live import LiveMapper
from ovmap.synthetic import make_synthetic_scene

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["experiment=ovmap_paper", "dataset.preset=tiny", *overrides])


def _same(a, b):
    assert torch.equal(a.point_instance, b.point_instance)
    assert torch.equal(a.best_view, b.best_view) and torch.equal(a.best_label, b.best_label)
    assert torch.equal(a.scores, b.scores)


@pytest.mark.parametrize("overrides", [[], ["merge.rule=min_ratio", "merge.threshold=0.5"]])
def test_live_map_equals_the_offline_map_of_the_same_frames(overrides):
    """After every frame, the snapshot is the offline map of the frames so far; the stream is
    added one frame at a time (the offline pipeline lifts batches of 8)."""
    cfg = _cfg(*overrides)
    scene = make_synthetic_scene("tiny", seed=0)
    live = LiveMapper(instantiate(cfg.pipeline), scene, instantiate(cfg.segmenter))
    n = len(scene.frames)
    checked = 0
    for i in range(n):
        live.add(scene.frames[i])
        if i + 1 in (5, n):
            prefix = dataclasses.replace(scene, frames=scene.frames.subset(range(i + 1)))
            offline = instantiate(cfg.pipeline).run(prefix, instantiate(cfg.segmenter))
            snap = live.snapshot()
            _same(snap, offline)
            assert snap.num_instances > 1 and snap.provenance["num_frames"] == i + 1
            checked += 1
    assert checked == 2


def test_live_masks_given_and_bad_use():
    cfg = _cfg()
    scene = make_synthetic_scene("tiny", seed=1, frames=4)
    segmenter = instantiate(cfg.segmenter)
    segmenter.prepare(scene)
    live = LiveMapper(instantiate(cfg.pipeline), scene)  # no segmenter: masks must come in
    with pytest.raises(InputError, match="no frame with valid depth"):
        live.snapshot()
    with pytest.raises(InputError, match="no masks and has no segmenter"):
        live.add(scene.frames[0])
    empty = dataclasses.replace(scene.frames[0], depth=torch.zeros_like(scene.frames[0].depth))
    live.add(empty, segmenter(scene.frames[0]))  # no valid depth: skipped
    assert live.skipped == [empty.name]
    for i in range(4):
        live.add(scene.frames[i], segmenter(scene.frames[i]))
    offline = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    _same(live.snapshot(), offline)
    with pytest.raises(InputError, match="pipeline=ovmap"):
        LiveMapper(instantiate(_cfg("experiment=frame_baseline").pipeline), scene)
