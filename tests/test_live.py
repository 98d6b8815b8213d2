"""LiveMapper with a prior: frames one at a time give the offline map exactly."""

import dataclasses

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.live.mapper import LiveMapper
from ovmap.synthetic import make_synthetic_scene

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # the framework's default pipeline (projection lift, OR 0.3, DBSCAN post-processing)
        return compose("config", ["dataset.preset=tiny", *overrides])


def _same(a, b):
    assert torch.equal(a.point_instance, b.point_instance)
    assert torch.equal(a.best_view, b.best_view) and torch.equal(a.best_label, b.best_label)
    assert torch.equal(a.scores, b.scores)


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["merge.rule=min_ratio", "merge.threshold=0.5"],
        ["merge=consensus", "merge.evidence=superpoint", "score.method=support_retention"],
    ],
)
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


@pytest.fixture(scope="module")
def b32():
    from ovmap.embed.clip import load_open_clip

    return load_open_clip("ViT-B-32", pretrained=None)  # random weights: no download


def test_live_features_equal_the_offline_embed_stage_and_are_computed_once(b32):
    """Consistency with our offline ``EmbedStage``: the live map's CLIP features after the last
    frame are the offline features of the offline map; a second snapshot encodes nothing."""
    from ovmap.embed.stage import EmbedStage

    cfg = _cfg()
    scene = make_synthetic_scene("tiny", seed=0, frames=8)
    segmenter = instantiate(cfg.segmenter)
    segmenter.prepare(scene)
    embed = EmbedStage(b32, views="best", crop="mask_box", batch_size=16)
    live = LiveMapper(instantiate(cfg.pipeline), scene, embed=embed)
    for i in range(4):
        live.add(scene.frames[i], segmenter(scene.frames[i]))
    mid = live.snapshot()
    assert mid.features is not None and live.embedded == mid.num_instances
    held = set(live._merger.best_frames().tolist())
    assert set(live._kept) == held and live.kept_frames <= 4
    for i in range(4, 8):
        live.add(scene.frames[i], segmenter(scene.frames[i]))
    before = live.embedded
    snap = live.snapshot()
    # only instances whose (best frame, best mask) is new were encoded
    old_keys = set(zip(mid.best_view.tolist(), mid.best_label.tolist()))
    new = sum(k not in old_keys for k in zip(snap.best_view.tolist(), snap.best_label.tolist()))
    assert live.embedded - before == new < snap.num_instances
    offline = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    _same(snap, offline)
    feats = embed(offline, scene, segmenter)
    torch.testing.assert_close(snap.features, feats, rtol=1e-4, atol=1e-5)
    again = live.embedded
    torch.testing.assert_close(live.snapshot().features, snap.features, rtol=0, atol=0)
    assert live.embedded == again  # nothing new: nothing encoded
    hits = live.query(["a chair", "a table"], top_k=3)
    expect = offline
    expect.features = feats
    assert [[h.instance for h in q] for q in hits] == [
        [h.instance for h in q] for q in expect.query(["a chair", "a table"], 3, encoder=b32)
    ]


def test_live_query_and_embed_misuse():
    from ovmap.embed.stage import EmbedStage
    from tests.embed.test_embed_stage import MeanColour

    cfg = _cfg()
    scene = make_synthetic_scene("tiny", seed=1, frames=2)
    live = LiveMapper(instantiate(cfg.pipeline), scene, instantiate(cfg.segmenter))
    with pytest.raises(InputError, match="no snapshot yet"):
        live.query(["a chair"])
    live.add(scene.frames[0])
    live.snapshot()
    with pytest.raises(InputError, match="needs an embed stage"):
        live.query(["a chair"])
    with pytest.raises(InputError, match="views=best"):
        LiveMapper(instantiate(cfg.pipeline), scene, embed=EmbedStage(MeanColour(), views="topk"))
    with pytest.raises(InputError, match="stream order"):
        live.add(scene.frames[0])


def _carried_ap(imap, scene):
    from eval import evaluate
    from ovmap.job import eval_scene_of
    from ovmap.live.mapper import carry_to

    carried = carry_to(imap, scene, max_distance=1e9)
    return evaluate([eval_scene_of(carried, scene.gt.instance_ids, True)], "class_agnostic")


def test_no_prior_cloud_grows_with_stable_ids_and_maps_the_room():
    """Without a prior the cloud grows from the frames; masks lifted earlier keep pointing at
    the same points, and the final map, carried to the true mesh, finds the room's objects."""
    cfg = _cfg("superpoints=none")
    scene = make_synthetic_scene("tiny", seed=0)
    segmenter = instantiate(cfg.segmenter)
    segmenter.prepare(scene)
    live = LiveMapper(instantiate(cfg.pipeline), None, name="tiny-live")
    sizes, first_points = [], None
    for i, frame in enumerate(scene.frames):
        live.add(frame, segmenter(frame))
        sizes.append(live.cloud.num_points)
        if i == 0:
            first_points = live.cloud.points.clone()
        if i in (4, 19):
            snap = live.snapshot()
            assert snap.points.shape[0] == live.cloud.num_points
            assert snap.scene_name == "tiny-live" and snap.provenance["prior"] is False
    assert sizes == sorted(sizes) and sizes[-1] > sizes[0]
    # the first frame's points are still the first rows, moved within their voxel
    moved = (live.cloud.points[: first_points.shape[0]] - first_points).norm(dim=1)
    assert float(moved.max()) < live.cloud.voxel * 3**0.5
    summary = _carried_ap(snap, scene).summary()
    assert summary["ap25"] > 0.5 and summary["ap50"] > 0.25  # measured: 0.68 / 0.36


def test_no_prior_needs_cloud_superpoints_and_skips_untracked_frames():
    scene = make_synthetic_scene("tiny", seed=1, frames=3)
    with pytest.raises(InputError, match="superpoints=felzenszwalb_cloud or none"):
        LiveMapper(instantiate(_cfg().pipeline), None)
    live = LiveMapper(instantiate(_cfg("superpoints=felzenszwalb_cloud").pipeline), None)
    segmenter = instantiate(_cfg().segmenter)
    segmenter.prepare(scene)
    lost = dataclasses.replace(
        scene.frames[0], cam_to_world=torch.full((4, 4), float("-inf"))
    )  # ScanNet's untracked frames
    live.add(lost, segmenter(scene.frames[0]))
    assert live.skipped == [lost.name] and live.cloud.num_points == 0
    with pytest.raises(InputError, match="no frame with valid depth and pose"):
        live.snapshot()
    for i in range(1, 3):
        live.add(scene.frames[i], segmenter(scene.frames[i]))
    snap = live.snapshot()
    assert snap.num_instances > 0 and snap.provenance["num_superpoints"] > 1


def test_no_prior_grown_mesh_gives_maps_on_the_fused_mesh():
    """experiment=live_no_prior: a TSDF grows beside the cloud; each snapshot is a map on the
    mesh extracted then (its vertices and faces, segmented with the offline Segmentator), and
    the final one, carried to the scan's mesh, finds the room's objects."""
    from ovmap.live.cli import live_mapper
    from ovmap.ops.tsdf import TSDFMesh

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("live", ["dataset.preset=tiny", "experiment=live_no_prior"])
    scene = make_synthetic_scene("tiny", seed=0, mesh="reconstructed")
    segmenter = instantiate(cfg.segmenter)
    segmenter.prepare(scene)
    live = live_mapper(cfg, None, name="tiny-live")
    assert isinstance(live.mesh, TSDFMesh) and live.pipeline.superpoints.method == "felzenszwalb"
    for i, frame in enumerate(scene.frames):
        live.add(frame, segmenter(frame))
        if i in (4, len(scene.frames) - 1):
            snap = live.snapshot()
            mesh = live.mesh.extract()
            assert torch.equal(snap.points, mesh.points)
            assert snap.provenance["grown"] == "mesh" and snap.provenance["prior"] is False
            assert live.mesh.num_frames == i + 1
    assert 0 < live.nbytes()["mesh"] and snap.num_instances > 3
    summary = _carried_ap(snap, scene).summary()
    assert summary["ap25"] > 0.6 and summary["ap50"] > 0.6  # measured: 0.74 / 0.74
    with pytest.raises(InputError, match=r"no segs\.json for its grown mesh"):
        live_mapper(OmegaConf.merge(cfg, {"superpoints": {"method": "precomputed"}}), None)
    with pytest.raises(InputError, match="mesh_carry must be > 0"):
        live_mapper(OmegaConf.merge(cfg, {"live": {"mesh_carry": 0.0}}), None)


@pytest.mark.parametrize("prior", [True, False])
def test_live_on_a_simulated_gpu_equals_the_cpu_tensor_ops(prior):
    """Device discipline (``ovmap.testing.fake_cuda``): with ``device=cuda`` every tensor of
    both modes stays on the device, and the map equals the CPU run of the same tensor ops."""
    from ovmap.ops.voxelmap import VoxelCloud
    from ovmap.testing import fake_cuda, torch_ops

    extra = [] if prior else ["superpoints=felzenszwalb_cloud"]
    scene = make_synthetic_scene("tiny", seed=0, frames=4)
    segmenter = instantiate(_cfg().segmenter)
    segmenter.prepare(scene)
    masks = [segmenter(scene.frames[i]) for i in range(4)]

    def run(device):
        cfg = _cfg(*torch_ops([f"device={device}", *extra]))
        cloud = None if prior else VoxelCloud(device=device)
        live = LiveMapper(instantiate(cfg.pipeline), scene if prior else None, cloud=cloud)
        for i in range(4):
            live.add(scene.frames[i], masks[i])
        return live.snapshot()

    cpu = run("cpu")
    with fake_cuda():
        gpu = run("cuda")
    assert gpu.point_instance.device.type == "cpu"  # maps come back to the CPU
    assert torch.equal(gpu.points, cpu.points)
    _same(gpu, cpu)
