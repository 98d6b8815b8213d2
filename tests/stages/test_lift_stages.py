"""The lift stages: ``lift=unproject`` and its released cleanup, configs, and the pipeline."""

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

from eval import evaluate, get_benchmark
from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.job import eval_scene_of
from ovmap.ops.lift import MaskFilter, lift_masks_by_unprojection
from ovmap.stages import DepthStage, LiftStage, UnprojectLiftStage
from ovmap.stages.lift import groups_per_frame, labels_on_depth_grid
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["dataset.preset=tiny", *overrides])


@pytest.fixture(scope="module")
def batch():
    scene = make_synthetic_scene("tiny", seed=0, frames=3)
    frames = [scene.frames[i] for i in range(3)]
    seg = SimulatedSegmenter(noise=0.0, seed=0)
    return scene, frames, [seg(f) for f in frames]


def test_unproject_stage_equals_the_op_and_scores_like_eq5(batch):
    scene, frames, masks = batch
    stage = UnprojectLiftStage(alpha=0.5, beta=2.0)
    res = stage(scene.points, frames, masks)
    labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
    K = torch.stack([f.K for f in frames])
    c2w = torch.stack([f.cam_to_world for f in frames])
    depth = torch.stack([f.depth for f in frames])
    op = lift_masks_by_unprojection(scene.points, labels, depth, K, c2w, 0.03)
    assert all(torch.equal(a, b) for a, b in zip(res.lifted, op))
    torch.testing.assert_close(res.scores, 0.5 * op.pixel_count + 2.0 * op.point_count.float())
    assert res.frame_index.tolist() == [frames[int(f)].index for f in op.mask_frame]
    assert res.lifted.num_masks > 10
    leaves = groups_per_frame(res, num_frames=3)
    assert sum(g.num_groups for g in leaves) == res.lifted.num_masks
    # min_points drops the masks attaching fewer points
    big = UnprojectLiftStage(min_points=200)(scene.points, frames, masks)
    assert bool((big.lifted.point_count >= 200).all())
    assert big.lifted.num_masks == int((op.point_count >= 200).sum())


def test_released_settings_reach_the_op(batch):
    scene, frames, masks = batch
    cfg = _cfg("lift=unproject_released")
    stage = instantiate(cfg.lift)
    assert isinstance(stage, UnprojectLiftStage)
    assert stage.voxel_size == 0.03 and stage.smooth_k == 20 and stage.drop_unlabelled
    assert stage.mask_filter == MaskFilter()  # the released ScanNet settings
    released = stage(scene.points, frames, masks)
    plain = UnprojectLiftStage()(scene.points, frames, masks)
    assert 0 < released.lifted.num_masks <= plain.lifted.num_masks
    depths = [f.depth for f in frames]  # explicit depths give the same result
    again = stage(scene.points, frames, masks, depths=depths)
    assert torch.equal(again.lifted.point_idx, released.lifted.point_idx)


def test_configs_compose():
    plain = _cfg("lift=unproject")
    assert plain.lift.radius == 0.03 and plain.lift.voxel_size is None
    assert plain.lift.smooth_k == 0 and not plain.lift.dbscan and not plain.lift.drop_unlabelled
    stage = instantiate(plain.lift)
    assert isinstance(stage, UnprojectLiftStage) and stage.mask_filter is None
    assert isinstance(instantiate(_cfg().lift), LiftStage)  # projection stays the default
    one = instantiate(
        _cfg("lift=unproject", "lift.dbscan=true", "lift.mask_filter.fraction_scope=frame").lift
    )
    assert one.mask_filter.fraction_scope == "frame" and one.voxel_size is None
    assert one.mask_filter.eps == 0.1 and isinstance(one.mask_filter.eps, float)
    with pytest.raises(ConfigCompositionException):
        _cfg("lift=unproject", "lift.mask_filter.epss=0.2")  # a typo in the nested node too
    with pytest.raises(ConfigCompositionException):
        _cfg("lift=unproject", "lift.mask_filter.min_points=many")
    depth = instantiate(_cfg("depth.rule=fill_holes").depth)
    assert (
        isinstance(depth, DepthStage)
        and depth.rule == "fill_holes"
        and depth.mode == "supplemented"
    )
    assert instantiate(_cfg().depth).rule == "paper"
    with pytest.raises(ConfigCompositionException):
        _cfg("lift=unproject", "lift.radiuss=0.05")  # a typo fails at compose time
    with pytest.raises(ConfigCompositionException):
        _cfg("lift=unproject", "lift.smooth_k=many")


def test_stage_errors(batch):
    for kwargs, match in [
        ({"radius": 0}, "radius"),
        ({"voxel_size": -0.1}, "voxel_size"),
        ({"smooth_k": -1}, "smooth_k"),
        ({"mask_filter": {"median_of": "height"}}, r"mask_filter\.median_of"),
        ({"mask_filter": {"fraction_scope": "scene"}}, r"mask_filter\.fraction_scope"),
        ({"mask_filter": {"eps": 0.0}}, r"mask_filter\.eps"),
        ({"mask_filter": {"min_samples": 0}}, r"mask_filter\.min_samples"),
        ({"mask_filter": {"min_fraction": 2.0}}, r"mask_filter\.min_fraction"),
        ({"mask_filter": {"radius": 0.1}}, "no setting radius"),
        ({"mask_filter": 3}, "must be a mapping"),
    ]:
        with pytest.raises(InputError, match=match):
            UnprojectLiftStage(**kwargs)
    scene, frames, masks = batch
    with pytest.raises(InputError, match="2 mask sets"):
        UnprojectLiftStage()(scene.points, frames, masks[:2])


def _ap50(cfg, scene):
    imap = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    result = evaluate(
        [eval_scene_of(imap, scene.gt.instance_ids, True)], get_benchmark("class_agnostic")
    )
    return imap, result.summary()["ap50"]


@pytest.mark.slow
@pytest.mark.parametrize("lift", ["unproject", "unproject_released"])
def test_ovmap_pipeline_with_unproject_lift_end_to_end(lift):
    scene = make_synthetic_scene("tiny", seed=0)
    imap, ap50 = _ap50(_cfg(f"lift={lift}", "segmenter.noise=0"), scene)
    # perfect masks: most objects found; adjacent 3 cm books merge under the 3 cm 1-NN radius,
    # which the projection lift's ray test keeps apart (it reaches AP50 >= 0.9 here)
    assert ap50 >= 0.55, ap50
    assert imap.num_instances > 10
    assert imap.provenance["stage_seconds"]["lift"] > 0
