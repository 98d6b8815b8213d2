"""Tests of the benchmarks (ScanNet200 splits, Replica, class-agnostic) and of EvalScene / EvalResult."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval import Benchmark, EvalInputError, EvalResult, EvalScene, evaluate, get_benchmark
from eval.classes import replica_classes, scannet200_classes
from eval.protocol import OVERLAPS

CHAIR, TABLE, WALL = 2, 4, 1  # ScanNet200 ids (wall is not evaluated)


def _segments(*segments):
    return np.concatenate([np.full(size, value, dtype=np.int64) for value, size in segments])


def test_scannet200_has_198_classes_with_splits():
    bench = get_benchmark("scannet200")
    assert len(bench.class_ids) == len(bench.class_names) == len(bench.splits) == 198
    assert "wall" not in bench.class_names and "floor" not in bench.class_names
    assert set(bench.splits) == {"head", "common", "tail"}
    all_classes = scannet200_classes()
    train_only = {c.name for c in all_classes if c.train_only}
    assert len(train_only) == 11 and train_only <= set(bench.class_names)
    assert bench.class_ids == tuple(c.id for c in all_classes if c.name not in ("wall", "floor"))
    assert not bench.agnostic and bench.gt_class_ids == bench.class_ids


def test_replica_has_48_classes_without_splits():
    bench = get_benchmark("replica")
    assert len(bench.class_ids) == 48 and bench.splits is None
    assert bench.class_names == tuple(c.name for c in replica_classes())


def test_unknown_benchmark_and_base_are_rejected():
    with pytest.raises(EvalInputError, match="unknown benchmark 'scannet'"):
        get_benchmark("scannet")
    with pytest.raises(EvalInputError, match="base must be one of"):
        get_benchmark("class_agnostic", base="coco")


def test_benchmark_rejects_inconsistent_fields():
    with pytest.raises(EvalInputError, match="match class_names"):
        Benchmark("b", (1, 2), ("a",))
    with pytest.raises(EvalInputError, match="one entry per class"):
        Benchmark("b", (1,), ("a",), splits=("head", "tail"))


def test_head_common_tail_are_nanmeans_of_per_class_ap():
    bench = get_benchmark("scannet200")
    splits = np.array(bench.splits)
    ap = np.full((198, len(OVERLAPS)), np.nan)
    head = np.flatnonzero(splits == "head")[:2]
    common = np.flatnonzero(splits == "common")[0]
    ap[head[0]] = 1.0
    ap[head[1]] = 0.5
    ap[common] = np.where(np.isclose(OVERLAPS, 0.25), 1.0, 0.2)
    summary = EvalResult(bench, ap, 1).summary()
    assert summary["head"] == pytest.approx(0.75)
    assert summary["common"] == pytest.approx(0.2)
    assert np.isnan(summary["tail"]) and np.isnan(summary["tail_ap50"])
    assert summary["common_ap25"] == 1.0 and summary["head_ap50"] == pytest.approx(0.75)
    assert summary["ap"] == pytest.approx((1.0 + 0.5 + 0.2) / 3)
    assert summary["ap25"] == pytest.approx(2.5 / 3)


def test_scannet200_scene_end_to_end():
    gt = _segments((CHAIR * 1000 + 1, 200), (TABLE * 1000 + 2, 300), (WALL * 1000 + 3, 400))
    masks = np.array([gt == CHAIR * 1000 + 1, gt == TABLE * 1000 + 2, gt == WALL * 1000 + 3])
    # The wall prediction has a label outside the benchmark: skipped.
    result = evaluate(
        [EvalScene("s", gt, masks, [CHAIR, CHAIR, WALL], [0.9, 0.8, 0.7])], "scannet200"
    )
    per_class = result.per_class()
    assert per_class["chair"] == {"ap": 1.0, "ap50": 1.0, "ap25": 1.0}
    assert per_class["table"] == {"ap": 0.0, "ap50": 0.0, "ap25": 0.0}
    assert np.isnan(per_class["bicycle"]["ap"])  # train-only class: no GT, NaN
    summary = result.summary()
    assert summary["ap"] == pytest.approx(0.5) and summary["head"] == pytest.approx(0.5)
    assert np.isnan(summary["common"]) and np.isnan(summary["tail"])


def test_class_agnostic_relabels_every_prediction():
    gt = _segments((CHAIR * 1000 + 1, 200), (TABLE * 1000 + 2, 300), (WALL * 1000 + 3, 400))
    masks = np.array([gt == CHAIR * 1000 + 1, gt == TABLE * 1000 + 2, gt == WALL * 1000 + 3])
    # Wrong and invalid labels; the wall prediction lies on void (wall is not a valid class).
    scene = EvalScene("s", gt, masks, [TABLE, 99999, CHAIR], [0.9, 0.8, 0.99])
    semantic = evaluate([scene], "scannet200").summary()
    agnostic = evaluate([scene], get_benchmark("class_agnostic")).summary()
    assert semantic["ap"] == 0.0
    assert agnostic == {"ap": 1.0, "ap50": 1.0, "ap25": 1.0}
    assert evaluate([scene], "class_agnostic").benchmark.base == "scannet200"


def test_class_agnostic_on_replica_uses_replica_classes_as_gt():
    bench = get_benchmark("class_agnostic", base="replica")
    assert bench.gt_class_ids == get_benchmark("replica").class_ids
    replica_id = bench.gt_class_ids[0]
    other = next(c for c in range(1, 10000) if c not in bench.gt_class_ids)
    gt = _segments((replica_id * 1000 + 1, 200), (other * 1000 + 2, 200))
    masks = np.array([gt == replica_id * 1000 + 1])
    result = evaluate([EvalScene("s", gt, masks, [0], [1.0])], bench)
    assert result.summary()["ap"] == 1.0  # the other-class instance is void, not a missed GT


def test_to_dict_is_json_with_none_for_nan():
    gt = _segments((CHAIR * 1000 + 1, 200))
    result = evaluate([EvalScene("s", gt, (gt > 0)[None], [CHAIR], [1.0])], "scannet200")
    d = json.loads(json.dumps(result.to_dict(), allow_nan=False))
    assert d["benchmark"] == "scannet200" and d["num_scenes"] == 1
    assert (d["ap"], d["ap50"], d["ap25"], d["head"], d["common"], d["tail"]) == (
        1.0,
        1.0,
        1.0,
        1.0,
        None,
        None,
    )
    assert d["splits"]["head"] == {"ap": 1.0, "ap50": 1.0, "ap25": 1.0}
    assert d["per_class"]["chair"]["ap"] == 1.0 and d["per_class"]["table"]["ap"] is None
    assert len(d["per_class"]) == 198


def test_table_prints_percent_with_one_decimal_for_classes_with_gt():
    bench = get_benchmark("replica")
    ap = np.full((48, len(OVERLAPS)), np.nan)
    ap[3] = 0.119
    table = EvalResult(bench, ap, 2).table()
    assert "11.9" in table and bench.class_names[3] in table
    assert bench.class_names[4] not in table.split("\n", 3)[-1]
    assert table.splitlines()[0].startswith("replica: 2 scenes, 1 of 48 classes with GT")


def test_eval_scene_checks_inputs_and_names_the_scene():
    gt = np.zeros(10, dtype=np.int64)
    with pytest.raises(EvalInputError, match=r"scene 'x'.*pred_masks must be \(P, N\) with N = 10"):
        EvalScene("x", gt, np.zeros((2, 9), bool), [1, 1], [0.5, 0.5])
    with pytest.raises(EvalInputError, match=r"scene 'x'.*pred_scores must be \(P,\) with P = 2"):
        EvalScene("x", gt, np.zeros((2, 10), bool), [1, 1], [0.5])
    with pytest.raises(EvalInputError, match=r"scene 'x'.*must be finite"):
        EvalScene("x", gt, np.zeros((1, 10), bool), [1], [np.nan])
    with pytest.raises(EvalInputError, match=r"scene 'x'.*gt_ids must be integers"):
        EvalScene("x", gt.astype(float), np.zeros((0, 10), bool), [], [])
    with pytest.raises(EvalInputError, match="given twice"):
        scene = EvalScene("x", gt, np.zeros((0, 10), bool), [], [])
        evaluate([scene, scene], "replica")
    with pytest.raises(EvalInputError, match="no scenes"):
        evaluate([], "replica")


def test_eval_scene_from_instance_ids():
    gt = _segments((CHAIR * 1000 + 1, 150), (TABLE * 1000 + 2, 150))
    point_instance = np.where(gt == CHAIR * 1000 + 1, 1, 0)
    point_instance[:10] = -1
    scene = EvalScene.from_instance_ids("s", gt, point_instance, [TABLE, CHAIR], [0.4, 0.6])
    assert scene.pred_masks.shape == (2, 300)
    np.testing.assert_array_equal(
        scene.pred_masks[1], (gt == CHAIR * 1000 + 1) & (point_instance >= 0)
    )
    assert scene.pred_masks.sum() == 290
    with pytest.raises(EvalInputError, match=r"scene 's'.*point_instance must be in -1\.\.1"):
        EvalScene.from_instance_ids("s", gt, np.full(300, 2), [TABLE, CHAIR], [0.4, 0.6])
    with pytest.raises(EvalInputError, match=r"point_instance must be \(N,\) with N = 300"):
        EvalScene.from_instance_ids("s", gt, np.zeros(3, int), [TABLE], [0.4])


def test_evaluate_streams_a_generator():
    gt = _segments((CHAIR * 1000 + 1, 200))
    seen = []

    def scenes():
        for i in range(3):
            seen.append(i)
            yield EvalScene(f"s{i}", gt, (gt > 0)[None], [CHAIR], [1.0])

    result = evaluate(scenes(), "scannet200")
    assert seen == [0, 1, 2] and result.num_scenes == 3 and result.summary()["ap"] == 1.0
