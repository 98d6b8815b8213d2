"""Tests of the simulated CropFormer-like segmenter on instance images built in code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.segment2d import Segmenter
from ovmap.synthetic import SimulatedSegmenter

H, W = 48, 64
A, B = 3001, 3002  # touching, equal depth → mergeable
C, D = 4001, 4002  # touching, D far behind C → never merged
E = 7001  # large, isolated
S = 6001  # small (25 px), isolated
T = 5001  # tiny (4 px) < min_area
BOXES = {  # id: (row0, row1, col0, col1, depth)
    A: (5, 20, 5, 20, 2.0),
    B: (5, 20, 20, 35, 2.0),
    C: (25, 40, 5, 20, 1.0),
    D: (25, 40, 20, 35, 3.0),
    E: (25, 45, 40, 62, 2.0),
    S: (5, 10, 45, 50, 2.0),
    T: (30, 32, 50, 52, 2.0),
}
VISIBLE = [A, B, C, D, E, S]  # at least min_area = 10 pixels

# Every corruption off; tests switch on the one they check.
OFF = dict(over_prob=0.0, under_prob=0.0, boundary_prob=0.0, miss_small_prob=0.0, spurious_rate=0.0)


def make_ids() -> torch.Tensor:
    ids = torch.zeros(H, W, dtype=torch.int64)
    for key, (r0, r1, c0, c1, _) in BOXES.items():
        ids[r0:r1, c0:c1] = key
    return ids


def make_frame(index: int = 0, rgb_size: tuple[int, int] = (H, W)) -> Frame:
    depth = torch.full((H, W), 4.0)
    for r0, r1, c0, c1, z in BOXES.values():
        depth[r0:r1, c0:c1] = z
    rgb_k = None
    if rgb_size != (H, W):  # the depth camera's K scaled to the colour grid (pixel centres)
        sy, sx = rgb_size[0] / H, rgb_size[1] / W
        rgb_k = torch.tensor([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1.0]])
    return Frame(
        rgb=torch.zeros(*rgb_size, 3, dtype=torch.uint8),
        depth=depth,
        K=torch.eye(3),
        cam_to_world=torch.eye(4),
        index=index,
        rgb_K=rgb_k,
        instance_ids=make_ids(),
    )


def box_mask(key: int) -> torch.Tensor:
    return make_ids() == key


def check_layout(masks: Masks2D, size=(H, W)) -> None:
    """Masks2D of the colour size, ids 1..M all present, scores descending."""
    assert isinstance(masks, Masks2D)
    assert tuple(masks.labels.shape) == size
    assert masks.labels.dtype == torch.int32 and masks.scores.dtype == torch.float32
    m = masks.num_masks
    present = torch.unique(masks.labels)
    assert present[present > 0].tolist() == list(range(1, m + 1))
    assert bool((masks.scores[:-1] >= masks.scores[1:]).all())


def shift_or(mask: np.ndarray, r: int, fill: bool, combine) -> np.ndarray:
    """Naive square-element morphology: combine the mask shifted by every offset in [-r, r]²,
    pixels from outside the image counting as ``fill``."""
    padded = np.pad(mask, r, constant_values=fill)
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out = combine(out, padded[r + dy : r + dy + H, r + dx : r + dx + W])
    return out


def test_is_a_segmenter_with_name_and_cache_key():
    seg = SimulatedSegmenter()
    assert isinstance(seg, Segmenter)
    assert seg.name == "simulated"
    assert seg.cache_key() == SimulatedSegmenter().cache_key()
    assert seg.cache_key().startswith("simulated(")
    assert seg.cache_key() != SimulatedSegmenter(noise=0.5).cache_key()
    assert seg.cache_key() != SimulatedSegmenter(seed=1).cache_key()
    assert seg.cache_key() != SimulatedSegmenter(boundary_px_max=4).cache_key()


def test_noise_zero_gives_ground_truth_masks():
    out = SimulatedSegmenter(noise=0.0, min_area=10).segment_with_truth(make_frame())
    check_layout(out.masks)
    assert sorted(out.source_ids.tolist()) == sorted(VISIBLE)
    assert out.masks.scores.tolist() == [1.0] * len(VISIBLE)
    assert out.source_ids.tolist() == sorted(VISIBLE)  # ties keep ground-truth id order
    for mask_id, source in enumerate(out.source_ids.tolist(), start=1):
        assert torch.equal(out.masks.labels == mask_id, box_mask(source))
    assert not bool((out.masks.labels[box_mask(T)] > 0).any())
    assert out.merged_ids.tolist() == [0] * len(VISIBLE)
    assert not bool(out.split.any()) and not bool(out.boundary_px.any())


def test_colour_size_differs_resizes_nearest():
    seg = SimulatedSegmenter(noise=0.0, min_area=20)  # T: 4 px native, 16 px at 2× — both dropped
    masks = seg(make_frame(rgb_size=(2 * H, 2 * W)))
    check_layout(masks, (2 * H, 2 * W))
    expected = Masks2D(labels=masks.labels[::2, ::2].contiguous(), scores=masks.scores)
    assert torch.equal(
        masks.labels, expected.labels.repeat_interleave(2, 0).repeat_interleave(2, 1)
    )
    gt = seg(make_frame())
    assert torch.equal(expected.labels, gt.labels)


def test_deterministic_per_seed_and_frame_index():
    seg = SimulatedSegmenter(seed=3)
    first = [seg(make_frame(i)) for i in range(5)]
    again = [SimulatedSegmenter(seed=3)(make_frame(i)) for i in reversed(range(5))][::-1]
    for a, b in zip(first, again):
        assert torch.equal(a.labels, b.labels) and torch.equal(a.scores, b.scores)
    distinct = {(tuple(m.scores.tolist()), m.labels.sum().item()) for m in first}
    assert len(distinct) == 5  # every frame index draws its own corruptions
    other_seed = SimulatedSegmenter(seed=4)(make_frame(0))
    assert not torch.equal(other_seed.scores, first[0].scores)


def test_default_noise_masks_are_well_formed():
    seg = SimulatedSegmenter()
    for i in range(10):
        out = seg.segment_with_truth(make_frame(i))
        check_layout(out.masks)
        m = out.masks.num_masks
        for field in (out.source_ids, out.merged_ids, out.split, out.boundary_px):
            assert field.shape == (m,)
        counts = torch.bincount(out.masks.labels.flatten().long(), minlength=m + 1)[1:]
        assert bool((counts >= seg.min_area).all())
        assert bool((out.masks.scores >= 0).all()) and bool((out.masks.scores <= 1).all())
        clean = (out.source_ids > 0) & (out.merged_ids == 0) & ~out.split & (out.boundary_px == 0)
        assert bool((out.masks.scores[clean] >= seg.score_min).all())


def test_over_segmentation_parts_cover_the_object():
    seg = SimulatedSegmenter(**{**OFF, "over_prob": 1.0}, over_min_frac=0.05, over_max_parts=3)
    big = [key for key in VISIBLE if int(box_mask(key).sum()) >= 0.05 * H * W]
    assert set(big) == {A, B, C, D, E}
    seen_parts = set()
    for i in range(6):
        out = seg.segment_with_truth(make_frame(i))
        check_layout(out.masks)
        for key in VISIBLE:
            ids = torch.nonzero(out.source_ids == key).flatten() + 1
            union = (out.masks.labels.unsqueeze(0) == ids.view(-1, 1, 1).int()).any(0)
            assert torch.equal(union, box_mask(key))
            if key in big:
                assert 2 <= ids.numel() <= 3
                assert bool(out.split[ids - 1].all())
                seen_parts.add(ids.numel())
            else:
                assert ids.numel() == 1 and not bool(out.split[ids - 1].any())
    assert seen_parts == {2, 3}


def test_under_segmentation_merges_only_touching_similar_depth():
    seg = SimulatedSegmenter(**{**OFF, "under_prob": 1.0})
    for i in range(3):
        out = seg.segment_with_truth(make_frame(i))
        check_layout(out.masks)
        assert out.masks.num_masks == len(VISIBLE) - 1
        merged = torch.nonzero(out.merged_ids).flatten()
        assert merged.numel() == 1
        k = int(merged[0])
        assert {int(out.source_ids[k]), int(out.merged_ids[k])} == {A, B}
        assert torch.equal(out.masks.labels == k + 1, box_mask(A) | box_mask(B))
        for key in (C, D, E, S):  # D touches C but lies 2 m behind it
            (idx,) = torch.nonzero(out.source_ids == key).flatten().tolist()
            assert torch.equal(out.masks.labels == idx + 1, box_mask(key))


def test_under_segmentation_ignores_invalid_depth():
    frame = make_frame()
    frame.depth[:, 19:21] = 0.0  # the A|B contact has no valid depth
    out = SimulatedSegmenter(**{**OFF, "under_prob": 1.0}).segment_with_truth(frame)
    assert not bool(out.merged_ids.any())


def test_boundary_changes_by_configured_px_and_respects_higher_scores():
    r = 2
    seg = SimulatedSegmenter(**{**OFF, "boundary_prob": 1.0}, boundary_px_min=r, boundary_px_max=r)
    signs = set()
    for i in range(8):
        out = seg.segment_with_truth(make_frame(i))
        check_layout(out.masks)
        assert set(out.boundary_px.abs().tolist()) <= {0, r}
        # S (5×5) eroded by 2 would keep 1 pixel < min_area, so its erosion is skipped.
        (s_idx,) = torch.nonzero(out.source_ids == S).flatten().tolist()
        assert int(out.boundary_px[s_idx]) in (0, r)
        # Naive expectation: morph each GT box, then the highest score (lowest id) owns a pixel.
        expected = np.zeros((H, W), dtype=np.int32)
        for mask_id in range(out.masks.num_masks, 0, -1):
            gt = box_mask(int(out.source_ids[mask_id - 1])).numpy()
            change = int(out.boundary_px[mask_id - 1])
            signs.add(np.sign(change))
            if change > 0:
                gt = shift_or(gt, change, False, np.logical_or)
            elif change < 0:
                gt = shift_or(gt, -change, True, np.logical_and)
            expected[gt] = mask_id
        assert np.array_equal(out.masks.labels.numpy(), expected)
    assert signs >= {-1, 1}
    # The isolated box E grows or shrinks by exactly r on every side.
    out = seg.segment_with_truth(make_frame(0))
    (e_idx,) = torch.nonzero(out.source_ids == E).flatten().tolist()
    rows, cols = torch.nonzero(out.masks.labels == e_idx + 1).unbind(1)
    r0, r1, c0, c1, _ = BOXES[E]
    grow = int(out.boundary_px[e_idx])
    assert (int(rows.min()), int(rows.max()) + 1) == (r0 - grow, r1 + grow)
    assert (int(cols.min()), min(int(cols.max()) + 1, W)) == (c0 - grow, min(c1 + grow, W))


def test_boundary_px_scales_with_noise():
    seg = SimulatedSegmenter(
        **{**OFF, "boundary_prob": 0.5}, noise=2.0, boundary_px_min=1, boundary_px_max=1
    )
    out = seg.segment_with_truth(make_frame(0))
    assert set(out.boundary_px.abs().tolist()) <= {0, 2}


def test_small_objects_missed_only_when_small():
    seg = SimulatedSegmenter(**{**OFF, "miss_small_prob": 1.0}, small_frac=0.01)  # < 30.7 px
    for i in range(3):
        out = seg.segment_with_truth(make_frame(i))
        assert sorted(out.source_ids.tolist()) == sorted(set(VISIBLE) - {S})
    kept = SimulatedSegmenter(**OFF, small_frac=0.01).segment_with_truth(make_frame(0))
    assert sorted(kept.source_ids.tolist()) == sorted(VISIBLE)


def test_spurious_masks_appear_with_lower_scores():
    seg = SimulatedSegmenter(**{**OFF, "spurious_rate": 3.0})
    spurious, true = [], []
    for i in range(20):
        out = seg.segment_with_truth(make_frame(i))
        check_layout(out.masks)
        spurious += out.masks.scores[out.source_ids == 0].tolist()
        true += out.masks.scores[out.source_ids > 0].tolist()
        assert sorted(out.source_ids[out.source_ids > 0].tolist()) == sorted(VISIBLE)
    assert len(spurious) > 0
    assert max(spurious) <= seg.spurious_score_max + 1e-6
    assert any(s < 0.7 for s in spurious)
    assert np.mean(spurious) < np.mean(true)
    assert min(true) >= seg.score_min
    # Default parameters produce spurious masks too.
    default = SimulatedSegmenter()
    assert any(
        bool((default.segment_with_truth(make_frame(i)).source_ids == 0).any()) for i in range(20)
    )


def test_empty_frame_gives_no_masks():
    frame = make_frame()
    frame.instance_ids.zero_()
    masks = SimulatedSegmenter(**OFF)(frame)
    assert masks.num_masks == 0 and not bool(masks.labels.any())


def test_missing_instance_ids_raises():
    frame = make_frame()
    frame.instance_ids = None
    with pytest.raises(InputError, match="synthetic frames with instance images"):
        SimulatedSegmenter()(frame)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"noise": -1.0}, "segmenter.noise must be >= 0; got -1.0"),
        ({"over_prob": 1.5}, r"segmenter.over_prob must be in \[0, 1\]; got 1.5"),
        ({"boundary_px_min": 3, "boundary_px_max": 1}, "boundary_px_min <= boundary_px_max"),
        ({"spurious_score_min": 0.9}, "spurious_score_min must be <= segmenter.spurious_score_max"),
        ({"over_max_parts": 1}, "segmenter.over_max_parts must be an int >= 2; got 1"),
        ({"errors": "mixed"}, "segmenter.errors must be one of iid, consistent; got 'mixed'"),
    ],
)
def test_bad_hyperparameters_raise(kwargs, message):
    with pytest.raises(InputError, match=message):
        SimulatedSegmenter(**kwargs)


def test_ascending_id_order_renumbers_ids_and_provenance_only():
    """``id_order="ascending"``: the same masks with ids by ascending score (the released
    OV-MAP code's numbering), each mask keeping its pixels, score and provenance; the same
    order ``PrecomputedSegmenter(id_order="ascending")`` gives the default masks read back."""
    from ovmap.segment2d import sort_by_score

    frame = make_frame()
    base = SimulatedSegmenter(seed=3).segment_with_truth(frame)
    up = SimulatedSegmenter(seed=3, id_order="ascending").segment_with_truth(frame)
    assert up.masks.num_masks == base.masks.num_masks > 2
    assert bool((up.masks.scores[1:] >= up.masks.scores[:-1]).all())
    assert torch.equal(up.masks.labels, sort_by_score(base.masks, descending=False).labels)
    for new in range(1, up.masks.num_masks + 1):  # the same mask under its new id
        old = int(base.masks.labels[up.masks.labels == new][0])
        assert torch.equal(up.masks.labels == new, base.masks.labels == old)
        assert float(up.masks.scores[new - 1]) == float(base.masks.scores[old - 1])
        for field in ("source_ids", "merged_ids", "split", "boundary_px"):
            assert getattr(up, field)[new - 1] == getattr(base, field)[old - 1]
    assert SimulatedSegmenter(id_order="descending").cache_key() == SimulatedSegmenter().cache_key()
    assert "id_order" in SimulatedSegmenter(id_order="ascending").cache_key()
    with pytest.raises(InputError, match="id_order"):
        SimulatedSegmenter(id_order="random")
