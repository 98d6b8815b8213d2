"""SAM3D as released (pipeline=sam3d, experiment=baseline_sam3d): wiring, errors, end to end."""

from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.pipeline import OVMapPipeline, SAM3DPipeline
from ovmap.run import run
from ovmap.stages import (
    DepthStage,
    LiftStage,
    MergeStage,
    PostprocessStage,
    SAM3DMergeStage,
    SuperpointStage,
    VoteStage,
)
from ovmap.stages.lift import labels_on_depth_grid
from ovmap.synthetic import make_synthetic_scene
from ovmap.testing import fake_cuda

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["dataset.preset=tiny", *overrides])


@pytest.fixture(scope="module")
def scene():
    return make_synthetic_scene("tiny", seed=0)


def test_baseline_experiments_are_sam3d_as_released():
    cfg = _cfg("experiment=baseline_sam3d")
    pipe = instantiate(cfg.pipeline)
    assert isinstance(pipe, SAM3DPipeline) and pipe.depth.mode == "raw"
    m = pipe.merge
    assert (m.voxel_size, m.match_radius, m.ratio, m.min_group_points) == (0.05, 1.5, 0.5, 50)
    assert (m.transfer_radius, m.ensemble) == (0.6, False)
    ens = instantiate(_cfg("experiment=baseline_sam3d_ensemble").pipeline)
    assert ens.merge.ensemble and ens.merge.ensemble_min_points == 20
    assert ens.superpoints.method == "felzenszwalb" and ens.superpoints.k_thresh == 0.01


def test_ovmap_pipeline_refuses_sam3d_merge():
    with pytest.raises(InstantiationException) as e:
        instantiate(_cfg("merge=sam3d").pipeline)
    assert isinstance(e.value.__cause__, InputError)
    with pytest.raises(InputError) as e:
        OVMapPipeline(
            DepthStage(), LiftStage(), SAM3DMergeStage(), SuperpointStage(), VoteStage(),
            PostprocessStage(),
        )  # fmt: skip
    for hint in ("pipeline=sam3d", "experiment=baseline_sam3d", "merge.rule=min_ratio"):
        assert hint in str(e.value)


def test_sam3d_pipeline_refuses_other_merges_and_a_hollow_ensemble():
    with pytest.raises(InputError, match="needs merge=sam3d"):
        SAM3DPipeline(DepthStage("raw"), MergeStage(), SuperpointStage("none"))
    with pytest.raises(InputError, match="superpoints=none"):
        SAM3DPipeline(DepthStage("raw"), SAM3DMergeStage(ensemble=True), SuperpointStage("none"))
    with pytest.raises(InputError, match="batch_size"):
        SAM3DPipeline(DepthStage("raw"), SAM3DMergeStage(), SuperpointStage("none"), batch_size=0)


@pytest.mark.slow
def test_pipeline_streams_what_the_stage_merges_in_one_go(scene):
    """The pipeline's batched, streamed run equals the stage on all frame clouds at once."""
    seg = instantiate(_cfg().segmenter)
    stage = SAM3DMergeStage()
    pipe = SAM3DPipeline(DepthStage("raw"), stage, SuperpointStage("none"), batch_size=3)
    imap = pipe.run(scene, seg)
    clouds = []
    for i in range(len(scene.frames)):
        f = scene.frames[i]
        labels = labels_on_depth_grid(seg(f), f)
        clouds.append(
            stage.frame_clouds(f.depth[None], labels[None], f.K, f.cam_to_world[None]).cloud(0)
        )
    expect = stage(clouds, scene.points)
    assert torch.equal(imap.point_instance, expect)
    k = imap.num_instances
    assert k > 3 and torch.equal(imap.scores, torch.ones(k))
    assert (imap.best_view == -1).all() and (imap.best_label == -1).all()
    assert imap.provenance["pipeline"] == "sam3d" and imap.provenance["num_frame_clouds"] == 20


@pytest.mark.slow
def test_baseline_sam3d_end_to_end(tmp_path):
    ap = run(_cfg("experiment=baseline_sam3d"), tmp_path)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["ap"] == pytest.approx(ap) and 0.0 < ap < 1.0
    imap = InstanceMap.load(next((tmp_path / "maps").glob("*.npz")))
    assert imap.provenance["pipeline"] == "sam3d" and imap.num_instances > 3


@pytest.mark.slow
def test_ensemble_on_fake_cuda_equals_cpu(scene):
    cfg = _cfg("experiment=baseline_sam3d_ensemble")
    cpu = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    with fake_cuda() as mode:
        cfg = _cfg("experiment=baseline_sam3d_ensemble", "device=cuda")
        gpu = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    assert mode.calls > 1000 and gpu.provenance["device"] == "cuda"
    assert torch.equal(gpu.point_instance, cpu.point_instance)
    assert (cpu.point_instance >= 0).all()  # the ensemble labels every point


def test_depth_scale_rereads_float32_depth_as_the_release_divides_its_png():
    """``merge.depth_scale=1000``: the frame clouds of float32 depth equal those of the
    release's float64 ``uint16 / 1000`` (the float32 values alone land up to 1.5e-7 m off)."""
    from ovmap.ops.sam3d import frame_clouds
    from ovmap.stages.sam3d import SAM3DMergeStage

    g = torch.Generator().manual_seed(0)
    mm = torch.randint(400, 4000, (2, 12, 16), generator=g)
    depth32 = mm.to(torch.float32) / 1000.0
    labels = torch.randint(0, 4, (2, 12, 16), generator=g)
    K = torch.tensor([[577.6, 0, 7.5], [0, 578.7, 5.5], [0, 0, 1.0]])
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[1, :3, 3] = torch.tensor([0.3, -0.2, 0.1])
    want = frame_clouds(mm.to(torch.float64) / 1000.0, labels, K, poses, 0.05)
    got = SAM3DMergeStage(depth_scale=1000).frame_clouds(depth32, labels, K, poses)
    assert torch.equal(got.coord, want.coord) and torch.equal(got.group, want.group)
    with pytest.raises(InputError, match=r"merge\.depth_scale"):
        SAM3DMergeStage(depth_scale=0)
