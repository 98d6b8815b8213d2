"""The main job's steps (ovmap/job.py), each alone: a hand-made scene of two boxes' worth of
points, a fake pipeline that returns a known map, and a run folder in tmp_path."""

import logging

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from ovmap import job as job_module
from ovmap.caches import CachingDepth, CachingSegmenter
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, GroundTruth, ListFrameSource, Scene
from ovmap.errors import InputError
from ovmap.job import (
    Job,
    Labeller,
    OutputFlags,
    build_job,
    embed_scene,
    load_scene,
    map_scene,
    resume_scene,
    run_scene,
    run_scenes,
    score_scene,
    write_outputs,
)
from ovmap.map import InstanceMap
from ovmap.run_folder import RunFolder, config_key
from ovmap.stages.depth import DepthStage

K = torch.tensor([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])


def _scene(name="room", gt=True, pose=None) -> Scene:
    """Six points, two boxes of three (GT instances 1001 and 2001), one 4×4 frame."""
    points = torch.tensor(
        [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1], [1, 1, 2], [1.1, 1, 2], [1, 1.1, 2]],
        dtype=torch.float32,
    )
    pose = torch.eye(4) if pose is None else pose
    frame = Frame(torch.zeros(4, 4, 3, dtype=torch.uint8), torch.ones(4, 4), K, pose, 0, "000000")
    ids = torch.tensor([1001, 1001, 1001, 2001, 2001, 2001])
    return Scene(
        name=name,
        points=points,
        colors=torch.full((6, 3), 128, dtype=torch.uint8),
        faces=None,
        frames=ListFrameSource([frame]),
        gt=GroundTruth(ids) if gt else None,
    )


def _map(scene: Scene) -> InstanceMap:
    """The map a perfect pipeline makes of ``_scene``: one instance per box."""
    return InstanceMap(
        scene_name=scene.name,
        points=scene.points,
        colors=scene.colors,
        point_instance=torch.tensor([0, 0, 0, 1, 1, 1]),
        scores=torch.tensor([0.9, 0.6]),
        provenance={"stage_seconds": {}},
    )


class _Pipeline:
    """Maps any scene as ``_map`` does; records what it was called with."""

    def __init__(self):
        self.calls = []

    def run(self, scene, segmenter):
        self.calls.append((scene.name, segmenter))
        return _map(scene)


class _Dataset:
    def __init__(self, *scenes):
        self.scenes = {s.name: s for s in scenes}

    def scene_names(self):
        return list(self.scenes)

    def load_scene(self, name):
        return self.scenes[name]


def _job(*scenes, key="key-1", resume=True, outputs=None, labeller=None, embedder=None) -> Job:
    scenes = scenes or (_scene(),)
    return Job(
        dataset=_Dataset(*scenes),
        segmenter=object(),
        pipeline=_Pipeline(),
        embedder=embedder,
        names=[s.name for s in scenes],
        config={"seed": 0},
        config_key=key,
        outputs=outputs or OutputFlags(pictures=False),
        labeller=labeller or Labeller("class_agnostic", "a {} in a scene"),
        resume=resume,
    )


@pytest.fixture
def rf(tmp_path):
    return RunFolder(tmp_path / "run", tmp_path / "run" / "benchmark")


def _cfg(*overrides):
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["dataset.preset=tiny", *overrides])


# ----- build -----------------------------------------------------------------------------------
def test_build_job_switches_the_caches_on_and_reads_the_flags(tmp_path):
    cfg = _cfg(f"cache_dir={tmp_path}", "pictures=false", "export_benchmark=true")
    job = build_job(cfg)
    assert isinstance(job.segmenter, CachingSegmenter)
    assert isinstance(job.pipeline.depth, CachingDepth)  # depth=supplemented renders
    assert job.pipeline.depth.cache_dir == tmp_path
    assert job.names == ["synthetic_tiny_s0"] and job.embedder is None
    assert job.config_key == config_key(cfg) and job.config["cache_dir"] == str(tmp_path)
    assert job.outputs.kinds() == ["map", "benchmark"] and job.resume
    assert not job.labeller.semantic

    plain = build_job(_cfg("depth=raw", "force=true"))  # no cache_dir; raw depth never cached
    assert not isinstance(plain.segmenter, CachingSegmenter)
    assert isinstance(plain.pipeline.depth, DepthStage) and not plain.resume
    raw = build_job(_cfg(f"cache_dir={tmp_path}", "depth=raw"))
    assert isinstance(raw.segmenter, CachingSegmenter)
    assert isinstance(raw.pipeline.depth, DepthStage)


def test_output_flags_name_the_kinds_a_manifest_must_list():
    assert OutputFlags().kinds() == ["map", "picture"]
    every = OutputFlags(pictures=True, export_benchmark=True, export_ply=True)
    assert every.kinds() == ["map", "benchmark", "ply", "picture"]


# ----- the steps of one scene ------------------------------------------------------------------
def test_load_scene_checks_the_cameras():
    assert load_scene(_Dataset(_scene()), "room").name == "room"
    sheared = torch.eye(4)
    sheared[0, 1] = 0.5
    with pytest.raises(InputError, match="scene bad: frame 0: pose is not a rigid"):
        load_scene(_Dataset(_scene("bad", pose=sheared)), "bad")


def test_resume_scene_trusts_only_a_recorded_scene_of_this_config(rf, caplog):
    job, scene = _job(), _scene()
    with caplog.at_level(logging.INFO, logger="ovmap"):
        assert resume_scene(job, rf, "room") is None  # never mapped: nothing said
        assert "room" not in caplog.text
        rf.record(write_outputs(_map(scene), scene, rf, job.outputs), job.config_key)
        resumed = resume_scene(job, rf, "room")
        assert torch.equal(resumed.point_instance, _map(scene).point_instance)
        assert "room: outputs complete, skipped (force=true recomputes)" in caplog.text
        caplog.clear()
        assert resume_scene(_job(key="key-2"), rf, "room") is None
        assert "room: saved outputs not trusted (made by another config)" in caplog.text
        caplog.clear()
        assert resume_scene(_job(resume=False), rf, "room") is None  # force / no saved maps
        assert caplog.text == ""


def test_map_scene_forgets_the_old_outputs_first(rf):
    job, scene = _job(), _scene()
    rf.record(write_outputs(_map(scene), scene, rf, job.outputs), "old-key")
    assert rf.manifest_path("room").is_file() and rf.map_path("room").is_file()
    imap = map_scene(job, rf, scene)
    assert not rf.manifest_path("room").exists() and not rf.map_path("room").exists()
    assert job.pipeline.calls == [("room", job.segmenter)]
    assert imap.config is job.config and imap.provenance["config_key"] == "key-1"


def test_embed_scene_gives_features_and_times_them():
    scene, imap = _scene(), _map(_scene())
    embed_scene(None, imap, scene, object())
    assert imap.features is None and "embed" not in imap.provenance["stage_seconds"]
    seen = []

    def embedder(imap, scene, segmenter):
        seen.append((imap.scene_name, scene.name, segmenter))
        return torch.eye(2, 4)

    segmenter = object()
    embed_scene(embedder, imap, scene, segmenter)
    assert seen == [("room", "room", segmenter)]
    assert torch.equal(imap.features, torch.eye(2, 4))
    assert imap.provenance["stage_seconds"]["embed"] >= 0


def test_labeller_builds_the_text_encoder_once_and_only_for_semantic_benchmarks(monkeypatch):
    built, labelled = [], []

    def text_encoder_for(config):
        built.append(config)
        return "encoder"

    def semantic_labels(imap, benchmark, encoder, template):
        labelled.append((imap.scene_name, benchmark, encoder, template))
        return torch.tensor([3, 5]), torch.tensor([0.9, 0.8])

    monkeypatch.setattr(job_module, "text_encoder_for", text_encoder_for)
    monkeypatch.setattr(job_module, "semantic_labels", semantic_labels)
    imap = _map(_scene())
    imap.config = {"embed": {"model": "ViT-B-32"}}
    assert Labeller("class_agnostic", "{}")(imap) is None and not built
    semantic = Labeller("scannet200", "a {}")
    assert semantic(imap).label_ids.tolist() == [3, 5]
    semantic(imap)
    assert built == [imap.config]  # built from the first map's config, then kept
    assert labelled == [("room", "scannet200", "encoder", "a {}")] * 2
    Labeller("replica", "{}", encoder="given")(imap)
    assert len(built) == 1 and labelled[-1][2] == "given"


@pytest.mark.parametrize(
    "how, expected",
    [("instance", [0.9, 0.6]), ("similarity", [0.5, -0.2]), ("product", [0.45, 0.0])],
)
def test_labeller_ranks_semantic_predictions_by_eval_semantic_score(monkeypatch, rf, how, expected):
    monkeypatch.setattr(
        job_module,
        "semantic_labels",
        lambda *a, **k: (torch.tensor([3, 5]), torch.tensor([0.5, -0.2])),
    )
    imap = _map(_scene())  # scores 0.9, 0.6
    pred = Labeller("scannet200", "a {}", encoder="given", semantic_score=how)(imap)
    assert pred.label_ids.tolist() == [3, 5]
    assert np.allclose(pred.scores, expected)
    # the evaluator and the benchmark files rank by the same scores; uniform overrides both
    scored = score_scene(imap, _scene(), False, pred.label_ids, pred.scores)
    assert np.allclose(scored.pred_scores, expected)
    assert score_scene(imap, _scene(), True, pred.label_ids, pred.scores).pred_scores.tolist() == [
        1.0,
        1.0,
    ]
    outputs = OutputFlags(pictures=False, export_benchmark=True, uniform_scores=False)
    write_outputs(imap, _scene(), rf, outputs, pred.label_ids, pred.scores)
    lines = (rf.bench_dir / "room.txt").read_text().splitlines()
    assert np.allclose([float(line.split()[2]) for line in lines], expected)


def test_labeller_refuses_an_unknown_semantic_score():
    with pytest.raises(InputError, match=r"eval\.semantic_score must be one of instance"):
        Labeller("scannet200", "a {}", semantic_score="softmax")


def test_write_outputs_writes_what_the_flags_ask_and_the_manifest_trusts_it(rf):
    scene, imap = _scene(), _map(_scene())
    every = OutputFlags(pictures=True, export_benchmark=True, export_ply=True)
    written = write_outputs(imap, scene, rf, every, label_ids=torch.tensor([3, 5]))
    assert set(written.kinds) == {"benchmark", "gt", "ply", "picture", "map"}
    assert len(written.masks) == 2 and all(p.is_file() for p in written.files())
    assert written.kinds["map"] == rf.map_path("room")
    assert (rf.bench_dir / "room.txt").read_text().split()[1:3] == ["3", "1.0"]
    rf.record(written, "key-1")
    assert rf.trusted("room", "key-1", every.kinds()) == (True, "")

    only_map = write_outputs(imap, _scene("bare", gt=False), rf, OutputFlags(pictures=False))
    assert set(only_map.kinds) == {"map"} and only_map.masks == []


def test_score_scene_is_the_evaluators_view_or_none_without_gt():
    imap = _map(_scene())
    assert score_scene(imap, _scene(gt=False), True, None) is None
    uniform = score_scene(imap, _scene(), True, None)
    assert uniform.pred_masks.shape == (2, 6) and uniform.pred_scores.tolist() == [1.0, 1.0]
    scored = score_scene(imap, _scene(), False, torch.tensor([3, 5]))
    assert np.allclose(scored.pred_scores, [0.9, 0.6]) and scored.pred_labels.tolist() == [3, 5]


# ----- the scenes in turn ----------------------------------------------------------------------
def test_run_scene_maps_a_new_scene_and_resumes_a_finished_one(rf):
    job = _job()
    done = run_scene(job, rf, "room")
    assert done.imap.num_instances == 2 and done.scored.name == "room"
    assert rf.trusted("room", job.config_key, job.outputs.kinds()) == (True, "")
    again = run_scene(job, rf, "room")
    assert len(job.pipeline.calls) == 1  # resumed, not mapped again
    assert torch.equal(again.imap.point_instance, done.imap.point_instance)


def test_run_scenes_streams_the_scenes_with_gt_and_times_every_scene(rf, caplog):
    job = _job(_scene("a"), _scene("b", gt=False))
    timings = {}
    with caplog.at_level(logging.INFO, logger="ovmap"):
        scored = run_scenes(job, rf, timings)
        first = next(scored)
        assert first.name == "a" and list(timings) == ["a"]  # b is not mapped yet
        assert list(scored) == []
    assert list(timings) == ["a", "b"] and [c[0] for c in job.pipeline.calls] == ["a", "b"]
    assert "scene 1/2: a" in caplog.text and "scene 2/2: b" in caplog.text
    assert "a: 2 instances in" in caplog.text and "b: 2 instances in" in caplog.text
