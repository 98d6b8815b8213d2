"""The score stage: support carried through the merge, each score.method, clean errors."""

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.ops.groups import BestView, make_groups
from ovmap.ops.lift import LiftedMasks
from ovmap.ops.merge import merge_frame_pair
from ovmap.stages.lift import mask_confidences
from ovmap.stages.score import SCORE_METHODS, InstanceSupport, ScoreStage, SeenFrames, scores_of
from ovmap.synthetic import make_synthetic_scene

t = torch.tensor


def _groups(points, score, frame, conf):
    g = make_groups(t(points), t([0] * len(points)), t([score]), t([frame]), t([1]))
    return g._replace(best=g.best._replace(masks=t([1]), confidence=t([conf])))


def test_support_adds_up_through_merges():
    a = _groups([0, 1, 2, 3], 4.0, 0, 0.5)
    b = _groups([1, 2, 3, 4], 9.0, 1, 0.25)
    c = _groups([2, 3, 4, 5], 1.0, 2, 1.0)
    m = merge_frame_pair(merge_frame_pair(a, b), c)
    assert m.num_groups == 1
    assert m.best.frame.tolist() == [1]  # the best view: frame 1's mask (eq. 5 score 9)
    assert m.best.masks.tolist() == [3] and m.best.confidence.tolist() == [1.75]
    lone = merge_frame_pair(a, _groups([8, 9], 2.0, 1, 0.5))  # no overlap: two groups
    assert lone.best.masks.tolist() == [1, 1]


def test_lift_confidences_are_the_masks_scores():
    masks = [
        Masks2D(torch.zeros(2, 2, dtype=torch.int32), t([0.9, 0.4])),
        Masks2D(torch.zeros(2, 2, dtype=torch.int32), t([0.7])),
    ]
    # lifted masks: frame 0 label 2, frame 1 label 1, frame 0 label 1
    lifted = LiftedMasks(
        t([0, 1, 2]), t([0, 1, 2]), t([0, 1, 0]), t([2, 1, 1]), t([1] * 3), t([1] * 3)
    )
    assert mask_confidences(masks, lifted, "cpu").tolist() == pytest.approx([0.4, 0.7, 0.9])


def test_scores_of_each_method():
    s = InstanceSupport(
        eq5=t([5.0, 9.0, 1.0]),
        masks=t([4, 1, 9]),
        seen=t([5, 1, 0]),
        confidence=t([0.8, 0.9, 0.5]),
        agreement=t([1.0, 0.5, 0.25]),
    )
    assert scores_of(s, "uniform").tolist() == [1.0, 1.0, 1.0]
    assert scores_of(s, "eq5").tolist() == [5.0, 9.0, 1.0]
    assert scores_of(s, "detection").tolist() == pytest.approx([0.8, 1.0, 0.0])  # unseen: 0
    assert scores_of(s, "views").tolist() == [4.0, 1.0, 9.0]
    assert scores_of(s, "support").tolist() == pytest.approx([2.0, 0.5, 0.75])
    with pytest.raises(InputError, match="no evidence"):  # no retention known
        scores_of(s, "support_retention")
    s.retention = t([0.25, 1.0, float("nan")])
    assert scores_of(s, "retention").tolist() == pytest.approx([0.25, 1.0, 0.0])  # unknown: 0
    assert scores_of(s, "support_retention").tolist() == pytest.approx([1.0, 0.5, 0.0])
    unknown = InstanceSupport(t([1.0]), t([-1]), t([-1]), t([float("nan")]), t([float("nan")]))
    with pytest.raises(InputError, match="no evidence"):
        scores_of(unknown, "views")
    with pytest.raises(InputError, match=r"score\.method must be one of"):
        ScoreStage("size")


def test_seen_frames_counts_visible_points():
    pts = t([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.0, 0.0, 3.0]])  # the last behind the first
    K = t([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]])
    frame = Frame(
        torch.zeros(4, 4, 3, dtype=torch.uint8), torch.full((4, 4), 2.0), K, torch.eye(4), 0
    )
    seen = SeenFrames(3, 0.03)
    seen.observe(pts, [frame, frame], torch.full((2, 4, 4), 2.0))
    assert seen.counts(t([0, 0, 1]), 2).tolist() == [[2, 0], [2, 0]]


@pytest.fixture(scope="module")
def tiny():
    register_configs()
    scene = make_synthetic_scene("tiny", seed=0)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfgs = {
            m: compose(
                "config", ["experiment=ovmap_paper", "dataset.preset=tiny", f"score.method={m}"]
            )
            for m in SCORE_METHODS
        }
    return scene, instantiate(cfgs["eq5"].segmenter), cfgs


def test_pipeline_scores(tiny):
    scene, segmenter, cfgs = tiny
    maps = {m: instantiate(cfg.pipeline).run(scene, segmenter) for m, cfg in cfgs.items()}
    ref = maps["eq5"]
    for m, imap in maps.items():  # the score changes nothing else
        assert torch.equal(imap.point_instance, ref.point_instance), m
        assert torch.equal(imap.best_view, ref.best_view), m
    assert maps["uniform"].scores.tolist() == [1.0] * ref.num_instances
    views = maps["views"].scores
    assert bool((views >= 1).all()) and torch.equal(views, views.round())
    assert bool(((maps["detection"].scores >= 0) & (maps["detection"].scores <= 1)).all())
    agreement = maps["agreement"].scores
    assert bool(((agreement > 0) & (agreement <= 1)).all())
    assert torch.allclose(maps["support"].scores, views.sqrt() * agreement)
    retention = maps["retention"].scores
    assert bool(((retention > 0) & (retention <= 1)).all()) and bool((retention < 1).any())
    assert torch.allclose(
        maps["support_retention"].scores, views.sqrt() * agreement * retention.sqrt()
    )


def test_retention_is_the_share_of_the_source_group_the_instance_keeps(tiny):
    scene, segmenter, cfgs = tiny
    pipeline = instantiate(cfgs["retention"].pipeline)
    imap = pipeline.run(scene, segmenter)
    merged, post = pipeline.trace.merged, pipeline.trace.post
    for k in range(imap.num_instances):
        group = int(post.source[k])
        group_points = int((merged.group_idx == group).sum())
        kept = int((imap.point_instance == k).sum())
        assert float(imap.scores[k]) == pytest.approx(min(kept / group_points, 1.0))
    with pytest.raises(InputError, match=r"group_points must be \(2,\)"):
        ScoreStage("retention").support(
            t([0, 1]), BestView(t([1.0, 1.0]), t([0, 0]), t([1, 2])), group_points=t([3])
        )


def test_live_refuses_frame_counting_scores(tiny):
    from ovmap.live.mapper import LiveMapper

    scene, _, cfgs = tiny
    with pytest.raises(InputError, match=r"score\.method=detection"):
        LiveMapper(instantiate(cfgs["detection"].pipeline), scene)
    LiveMapper(instantiate(cfgs["support"].pipeline), scene)  # no frames needed


def test_job_warns_when_the_evaluation_would_ignore_the_score(caplog):
    from ovmap.job import build_job

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["dataset.preset=tiny", "score.method=support"])
        quiet = compose(
            "config", ["dataset.preset=tiny", "score.method=support", "eval.uniform_scores=false"]
        )
    with caplog.at_level("WARNING", logger="ovmap"):
        build_job(cfg)
    assert "add eval.uniform_scores=false" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="ovmap"):
        build_job(quiet)
    assert "uniform_scores" not in caplog.text


@pytest.mark.parametrize(
    "overrides,want",
    [
        ([], 0.03),
        (["lift.depth_tolerance=0.05"], 0.05),
        (["lift.depth_tolerance=0.05", "score.depth_tolerance=0.02"], 0.02),
        (["lift=unproject"], 0.03),
    ],
)
def test_score_depth_tolerance_follows_the_lift_unless_set(overrides, want):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["dataset.preset=tiny", "score.method=detection", *overrides])
    pipeline = instantiate(cfg.pipeline)
    assert pipeline.score.depth_tolerance == want
    seen = pipeline.score.start(10)
    assert seen is not None and seen.depth_tolerance == want
    assert ScoreStage().depth_tolerance == 0.03
