"""ovmap.compare: the error colouring's matching, against the evaluator's own (eval.protocol)."""

import numpy as np
import pytest
import torch

from eval import get_benchmark
from eval.protocol import match_scene
from ovmap.compare import (
    FALSE_POSITIVE_COLOR,
    IGNORED_COLOR,
    MISSED_COLOR,
    NONE_COLOR,
    compare_instances,
    error_colors,
    scene_ap,
)
from ovmap.errors import InputError
from ovmap.synthetic import make_synthetic_scene


def _blocks(*sizes_and_ids):
    return torch.tensor([i for n, i in sizes_and_ids for _ in range(n)], dtype=torch.int64)


def test_matched_false_positive_missed_ignored():
    # GT: A 200, B 200, C 150, D 50 (too small to count), void 150 (unannotated, and a wall:
    # class 1 is not a ScanNet200 instance class)
    gt = _blocks((200, 2001), (200, 4001), (150, 5001), (50, 6001), (100, 0), (50, 1001))
    # pred 0 = A exactly; pred 1 = 120 of B (IoU 0.6); pred 2 = the other 80 of B + 70 of C
    # (matches nothing: a false positive); pred 3 = on the void (ignored); C's other 80 and D
    # have no prediction
    pred = torch.full_like(gt, -1)
    pred[:200] = 0
    pred[200:320] = 1
    pred[320:470] = 2
    pred[600:750] = 3
    c = compare_instances(pred, gt)
    assert c.gt_ids.tolist() == [2001, 4001, 5001]  # D (50 points) is left out, as the evaluator
    assert c.pred_match.tolist() == [0, 1, -1, -1]
    assert c.gt_match.tolist() == [0, 1, -1]
    assert c.false_positive.tolist() == [False, False, True, False]
    assert c.ignored.tolist() == [False, False, False, True]
    assert c.missed.tolist() == [False, False, True]
    assert c.matched_iou()[:2].tolist() == pytest.approx([1.0, 0.6])
    assert c.merged == {} and c.split == {}


def test_merged_and_split():
    gt = _blocks((200, 2001), (200, 2002), (300, 4001))
    # pred 0 holds all of 1001 and 1002 (a merge: IoU 0.5 with each, matches neither);
    # 2001 is cut in three: 120 / 120 / 60 points (a split: none reaches IoU 0.5)
    pred = _blocks((400, 0), (120, 1), (120, 2), (60, 3))
    c = compare_instances(pred, gt, min_region_size=10)
    assert c.num_matched == 0
    assert c.merged == {0: [0, 1]}
    assert c.split == {2: [1, 2, 3]}  # 60 / 300 = 0.2 counts as a part
    lines = c.legend()
    assert lines == [
        "merged: prediction 0 holds GT 2001, 2002",
        "split: GT 4001 over predictions 1, 2, 3",
    ]


def test_matching_is_the_evaluators_at_half_iou():
    """Consistency with the evaluator (not fidelity to ScanNet's script, which eval's own tests
    check): the matched pairs are exactly the (GT, prediction) pairs eval.protocol finds with
    IoU > 0.5, on a real map of a generated scene."""
    scene = make_synthetic_scene("tiny", seed=0)
    gt = scene.gt.instance_ids
    g = torch.Generator().manual_seed(1)
    # a noisy map: the GT instances, a third of each instance's points moved to a neighbour id
    _, dense = torch.unique(gt, return_inverse=True)
    pred = dense.clone()
    noisy = torch.rand(pred.shape[0], generator=g) < 0.35
    pred[noisy] = (pred[noisy] + 1) % int(dense.max() + 1)
    k = int(pred.max()) + 1
    c = compare_instances(pred, gt, num_instances=k)
    masks = (pred[None, :] == torch.arange(k)[:, None]).numpy()
    counted = get_benchmark("class_agnostic").gt_class_ids  # ScanNet200's: no wall, no floor
    m = match_scene(
        gt.numpy(), masks, np.zeros(k), np.ones(k), counted, agnostic_label=0, name=scene.name
    )
    inter = m.pair_intersections
    iou = inter / (m.gt_vert_counts[m.pair_gt] + m.pred_vert_counts[m.pair_pred] - inter)
    eval_pairs = {
        (int(m.gt_instance_ids[gi]), int(m.pred_index[pi]))
        for gi, pi, v in zip(m.pair_gt, m.pair_pred, iou)
        if v > 0.5
    }
    ours = {(int(c.gt_ids[j]), int(p)) for j, p in enumerate(c.gt_match.tolist()) if p >= 0}
    assert ours == eval_pairs and len(ours) > 5
    assert 0 < c.false_positive.sum() and 0 < c.missed.sum()  # the noise costs something


def test_error_colors_pair_both_sides():
    gt = _blocks((200, 2001), (200, 4001), (200, 5001), (100, 0))
    pred = _blocks((200, 1), (200, -1), (200, 0), (100, 2))  # 2001 missed; pred 2 on void
    pred[:20] = 3  # a small stray prediction on A (< 100 points: ignored)
    c = compare_instances(pred, gt)
    pc, gc = error_colors(c, pred, gt)
    assert torch.equal(pc[100], gc[100]) and torch.equal(pc[500], gc[500])  # matched pairs
    assert not torch.equal(pc[100], pc[500])  # two pairs, two colours
    assert gc[300].tolist() == list(MISSED_COLOR)
    assert pc[300].tolist() == list(NONE_COLOR)  # no prediction there
    assert pc[650].tolist() == list(IGNORED_COLOR) and gc[650].tolist() == list(NONE_COLOR)
    assert pc[5].tolist() == list(IGNORED_COLOR)
    fp = torch.tensor([0] * 300 + [1] * 300, dtype=torch.int64)
    one = torch.full((600,), 2001)  # one GT instance, two halves
    pc2, _ = error_colors(compare_instances(fp, one), fp, one)
    assert pc2[0].tolist() == list(FALSE_POSITIVE_COLOR)  # IoU 0.5 is not > 0.5


def test_scene_ap_and_errors():
    gt = _blocks((150, 2001), (150, 4001))
    assert scene_ap(_blocks((150, 0), (150, 1)), gt) == {"ap": 1.0, "ap50": 1.0, "ap25": 1.0}
    half = scene_ap(_blocks((150, 0), (150, -1)), gt)
    assert 0 < half["ap"] < 1
    with pytest.raises(InputError, match="same"):
        compare_instances(torch.zeros(3, dtype=torch.int64), torch.zeros(4, dtype=torch.int64))
    with pytest.raises(InputError, match=">= -1"):
        compare_instances(torch.tensor([-2]), torch.tensor([0]))
