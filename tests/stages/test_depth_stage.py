"""The depth stage's synthetic-depth sources (splat, release_cloud), millimetre rounding, cache keys."""

import logging

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from ovmap.caches import KEY_FILE, CachingDepth
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, ListFrameSource, Scene
from ovmap.errors import InputError
from ovmap.ops.dense_cloud import fuse_dense_cloud, render_points_one_pixel, round_depth_mm
from ovmap.stages.depth import DepthStage
from ovmap.synthetic import make_synthetic_scene

register_configs()


@pytest.fixture(scope="module")
def tiny():
    scene = make_synthetic_scene("tiny", seed=0)  # 20 frames of 240 x 320
    frames = [scene.frames[i] for i in range(len(scene.frames))]
    clean = torch.stack([scene.frames.render(i, artefacts=False).depth for i in range(len(frames))])
    return scene, frames, clean


def _wall_scene(poses: list[torch.Tensor]) -> Scene:
    """A 2 m x 2 m wall 1.5 m in front of every camera, 64 x 64 depth, the wall as the scan."""
    side = torch.linspace(-1.0, 1.0, 81)
    xy = torch.stack(torch.meshgrid(side, side, indexing="ij"), -1).reshape(-1, 2)
    points = torch.cat([xy, torch.full((len(xy), 1), 1.5)], 1)
    K = torch.tensor([[200.0, 0, 31.5], [0, 200.0, 31.5], [0, 0, 1]])
    frames = [
        Frame(torch.zeros(64, 64, 3, dtype=torch.uint8), torch.full((64, 64), 1.5), K, p, i)
        for i, p in enumerate(poses)
    ]
    colors = torch.zeros(len(points), 3, dtype=torch.uint8)
    return Scene("wall", points, colors, None, ListFrameSource(frames))


def test_release_cloud_fuses_every_stride_th_lifted_frame_and_draws_it_one_pixel_per_point(tiny):
    scene, frames, _ = tiny
    stage = DepthStage("synthetic", source="release_cloud", cloud_stride=7)
    stage.prepare(scene)
    fused = [0, 7, 14]  # of the 20 frames the pipeline lifts
    want_cloud = fuse_dense_cloud(
        torch.stack([frames[i].depth for i in fused]),
        torch.stack([frames[i].K for i in fused]),
        torch.stack([frames[i].cam_to_world for i in fused]),
        scene.points,
    )
    got = stage(scene.points, frames[3:5])
    assert torch.equal(stage._dense, want_cloud)
    K = torch.stack([f.K for f in frames[3:5]]).double()
    c2w = torch.stack([f.cam_to_world for f in frames[3:5]]).double()
    want = render_points_one_pixel(want_cloud, K, c2w, frames[0].image_size).float()
    assert got.dtype == torch.float32 and torch.equal(got, want)


@pytest.mark.slow
def test_release_cloud_holes_differ_from_splats_and_its_depth_is_true(tiny):
    scene, frames, clean = tiny
    splat = DepthStage("synthetic")
    splat.prepare(scene)
    release = DepthStage("synthetic", source="release_cloud")  # frames 0 and 10 fused
    release.prepare(scene)
    a, b = splat(scene.points, frames), release(scene.points, frames)  # (20, H, W)
    assert float((a > 0).float().mean()) > 0.99  # splats cover the image
    filled = float((b > 0).float().mean())
    assert 0.1 < filled < 0.6  # one pixel per point of two frames' cleaned depth: holes
    assert float(((a > 0) != (b > 0)).float().mean()) > 0.3
    both = (b > 0) & (clean > 0)
    err = (b - clean).abs()[both]
    assert float(err.median()) < 0.01 and float((err < 0.03).float().mean()) > 0.95
    # supplemented as released: raw depth kept wherever it is valid, holes from the cloud
    sup = DepthStage("supplemented", source="release_cloud", rule="fill_holes")
    sup.prepare(scene)
    raw = torch.stack([f.depth for f in frames])
    filled_sup = sup(scene.points, frames)
    assert torch.equal(filled_sup[raw > 0], raw[raw > 0])
    assert torch.equal(filled_sup[raw == 0], b[raw == 0])


@pytest.mark.slow
def test_release_cloud_runs_in_the_pipeline(tiny):
    scene, _, _ = tiny
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            [
                "experiment=ovmap_paper",
                "dataset.preset=tiny",
                "segmenter.noise=0",
                "depth.rule=fill_holes",
                "depth.source=release_cloud",
                "depth.round_mm=true",
                "depth.cache_dir=null",
            ],
        )
    pipeline = instantiate(cfg.pipeline)
    assert (pipeline.depth.source, pipeline.depth.round_mm, pipeline.depth.rule) == (
        "release_cloud",
        True,
        "fill_holes",
    )
    imap = pipeline.run(scene, instantiate(cfg.segmenter))
    assert imap.provenance["num_frames"] == 20 and imap.num_instances > 5
    assert pipeline.depth._dense is not None and pipeline.depth._dense.shape[0] > 10000


def test_round_mm_truncates_either_source_to_whole_millimetres(tiny):
    scene, frames, _ = tiny
    for source in ("splat", "release_cloud"):
        exact = DepthStage("synthetic", source=source)
        exact.prepare(scene)
        rounded = DepthStage("synthetic", source=source, round_mm=True)
        rounded.prepare(scene)
        a, b = exact(scene.points, frames[:2]), rounded(scene.points, frames[:2])
        if source == "splat":
            assert torch.equal(b, round_depth_mm(a))
        mm = b.double() * 1000
        assert torch.allclose(mm, mm.round(), atol=1e-3) and torch.equal(b > 0, a > 0)
        assert 0 <= float((a - b).min()) and float((a - b).max()) < 1.001e-3


def test_cache_key_of_the_defaults_is_unchanged_and_the_new_settings_enter_it(tiny, tmp_path):
    scene, frames, _ = tiny
    default = DepthStage("synthetic")
    default.prepare(scene)
    legacy = (default._spacing, 1.0, True, True, 64, "numba-f64")  # the key as it always was
    assert default.cache_key() == repr(legacy)
    rounded = DepthStage("synthetic", round_mm=True)
    rounded.prepare(scene)
    assert rounded.cache_key() == repr((*legacy, "round_mm"))
    keys = set()
    for kw in (
        {},
        {"cloud_stride": 5},
        {"cloud_max_z": 2.0},
        {"cloud_distance": 0.05},
        {"round_mm": True},
        {"cloud_depth_scale": 1000},
    ):
        stage = DepthStage("synthetic", source="release_cloud", **kw)
        stage.prepare(scene)
        assert stage.cache_key().startswith("('release_cloud-np'")
        keys.add(stage.cache_key())
    assert len(keys) == 6
    # another scan of the same cloud (other raw depth, same poses) is another cache
    noisy = DepthStage("synthetic", source="release_cloud")
    noisy.prepare(make_synthetic_scene("tiny", seed=0, artefacts={"depth_noise": False}))
    assert noisy.cache_key() not in keys

    splat = CachingDepth(DepthStage("synthetic"), tmp_path)
    splat.prepare(scene)
    splat(scene.points, frames[:2])
    first = CachingDepth(DepthStage("synthetic", source="release_cloud"), tmp_path)
    first.prepare(scene)
    assert first.folder != splat.folder
    assert "release_cloud, cloud_stride" in (first.folder / KEY_FILE).read_text()
    miss = first(scene.points, frames[:2])
    assert (first.misses, first.hits) == (2, 0)
    again = CachingDepth(DepthStage("synthetic", source="release_cloud"), tmp_path)
    again.prepare(scene)
    hit = again(scene.points, frames[:2])
    assert (again.misses, again.hits) == (0, 2) and torch.equal(hit, miss)
    assert again.inner._dense is None  # every frame cached: nothing was fused


def test_frames_with_non_finite_poses_are_skipped_with_a_warning(caplog):
    good = torch.eye(4)
    bad = torch.eye(4)
    bad[0, 3] = float("-inf")
    scene = _wall_scene([good, bad, good.clone(), bad.clone()])
    stage = DepthStage("synthetic", source="release_cloud", cloud_stride=1)
    with caplog.at_level(logging.WARNING, logger="ovmap.stages.depth"):
        stage.prepare(scene)
    assert "skips 2 of the 4 frames" in caplog.text and "000001, 000003" in caplog.text
    depth = stage(scene.points, [scene.frames[0]])
    assert bool(torch.isfinite(depth).all())
    assert float((depth > 0).float().mean()) > 0.5
    assert torch.allclose(depth[depth > 0], torch.tensor(1.5), atol=1e-6)
    with pytest.raises(InputError, match="no frame with a finite pose among the 2"):
        DepthStage("synthetic", source="release_cloud", cloud_stride=1).prepare(
            _wall_scene([bad, bad.clone()])
        )


def test_release_cloud_needs_a_prepared_scene():
    scene = _wall_scene([torch.eye(4)])
    stage = DepthStage("supplemented", source="release_cloud")
    with pytest.raises(InputError, match=r"scene stream.*use depth.source=splat"):
        stage.prepare_cloud(scene.points, 0.025)
    with pytest.raises(InputError, match=r"call prepare\(scene\)"):
        stage(scene.points, [scene.frames[0]])
    stage.prepare(scene)
    with pytest.raises(InputError, match=r"call prepare\(scene\)"):
        stage(scene.points + 1.0, [scene.frames[0]])  # another cloud than the prepared one


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"source": "mesh"}, r"depth.source must be one of splat, release_cloud; got 'mesh'"),
        ({"cloud_stride": 0}, "depth.cloud_stride must be an int >= 1; got 0"),
        ({"cloud_stride": 2.5}, "depth.cloud_stride must be an int >= 1; got 2.5"),
        ({"cloud_stride": True}, "depth.cloud_stride must be an int >= 1; got True"),
        ({"cloud_max_z": float("nan")}, "depth.cloud_max_z must be a number of metres"),
        ({"cloud_max_z": "high"}, "depth.cloud_max_z must be a number of metres"),
        ({"cloud_distance": 0.0}, "depth.cloud_distance must be > 0 metres; got 0.0"),
        ({"cloud_distance": None}, "depth.cloud_distance must be a number > 0 metres; got None"),
        ({"round_mm": "yes"}, "depth.round_mm must be true or false; got 'yes'"),
    ],
)
def test_bad_settings_are_refused(kw, message):
    with pytest.raises(InputError, match=message):
        DepthStage("supplemented", **kw)


def test_the_depth_configs_carry_the_new_keys():
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for option in ("synthetic", "supplemented"):
            cfg = compose("config", [f"depth={option}"])
            stage = instantiate(cfg.depth)
            assert (stage.source, stage.cloud_stride, stage.cloud_max_z) == ("splat", 10, 3.0)
            assert (stage.cloud_distance, stage.round_mm) == (0.08, False)
        cfg = compose(
            "config",
            ["depth=supplemented", "depth.source=release_cloud", "depth.cloud_max_z=inf"],
        )
        stage = instantiate(cfg.depth)
        assert stage.source == "release_cloud" and stage.cloud_max_z == float("inf")
        with pytest.raises(
            InstantiationException,
            match=r"depth.source must be one of splat, release_cloud; got 'splats'",
        ):
            instantiate(compose("config", ["depth=synthetic", "depth.source=splats"]).depth)
