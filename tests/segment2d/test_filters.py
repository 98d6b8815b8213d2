"""Tests of the reference code's 2D mask filters on hand-made label images."""

from __future__ import annotations

import pytest
import torch

from ovmap.data.types import Masks2D
from ovmap.errors import InputError
from ovmap.segment2d import border_band, filter_masks


def filter_masks_naive(masks: Masks2D, min_score, border_frac, max_border_ratio) -> Masks2D:
    """Obviously-correct loop over masks and pixels."""
    height, width = masks.labels.shape
    rows, cols = round(border_frac * height), round(border_frac * width)
    labels = masks.labels.tolist()
    kept = []
    for mask_id in range(1, masks.num_masks + 1):
        area = in_band = 0
        for r in range(height):
            for c in range(width):
                if labels[r][c] == mask_id:
                    area += 1
                    band = r < rows or r >= height - rows or c < cols or c >= width - cols
                    in_band += band
        if masks.scores[mask_id - 1] >= min_score and in_band <= max_border_ratio * area:
            kept.append(mask_id)
    new = torch.zeros(height, width, dtype=torch.int32)
    for new_id, old_id in enumerate(kept, start=1):
        new[masks.labels == old_id] = new_id
    return Masks2D(new, masks.scores[[k - 1 for k in kept]])


def test_border_band_width_follows_fraction():
    band = border_band(50, 100, 0.02)  # 1 row, 2 columns
    assert band[0].all() and band[-1].all() and band[:, :2].all() and band[:, -2:].all()
    assert not band[1:-1, 2:-2].any()
    assert not border_band(50, 100, 0.0).any()


def test_score_cut_keeps_threshold_and_relabels_in_order():
    labels = torch.zeros(20, 20, dtype=torch.int32)
    for k in range(4):
        labels[5 + 3 * k : 7 + 3 * k, 5:15] = k + 1
    scores = torch.tensor([0.9, 0.69, 0.7, 0.95])
    out = filter_masks(Masks2D(labels, scores), min_score=0.7)
    assert out.scores.tolist() == pytest.approx([0.9, 0.7, 0.95])
    assert torch.equal(out.labels == 1, labels == 1)
    assert not (out.labels[labels == 2]).any()  # dropped mask's pixels become 0
    assert torch.equal(out.labels == 2, labels == 3)
    assert torch.equal(out.labels == 3, labels == 4)
    assert out.labels.dtype == torch.int32 and out.scores.dtype == torch.float32


def test_border_rule_drops_masks_mostly_in_the_band():
    labels = torch.zeros(50, 50, dtype=torch.int32)  # band: 1 px on every edge
    labels[0, 10:20] = 1  # all 10 px in the band → dropped
    labels[0, 25:32] = 2  # 7 of 10 px in the band: exactly 70 % → kept
    labels[1, 25:28] = 2
    labels[0, 35:43] = 3  # 8 of 10 px → dropped
    labels[1, 35:37] = 3
    labels[20:30, 20:30] = 4  # interior → kept
    labels[10:40, 0] = 5  # left edge strip plus interior body → 30 of 130 px → kept
    labels[10:20, 1:11] = 5
    masks = Masks2D(labels, torch.full((5,), 0.9))
    out = filter_masks(masks)
    assert out.num_masks == 3
    assert torch.equal(out.labels == 1, labels == 2)
    assert torch.equal(out.labels == 2, labels == 4)
    assert torch.equal(out.labels == 3, labels == 5)
    stricter = filter_masks(masks, max_border_ratio=0.5)
    assert torch.equal(stricter.labels == 1, labels == 4)


def test_matches_naive_loop_on_random_masks():
    gen = torch.Generator().manual_seed(0)
    for trial in range(5):
        labels = torch.randint(0, 8, (12, 17), generator=gen, dtype=torch.int32)
        labels[:, :6] = torch.where(labels[:, :6] > 3, labels[:, :6], 0)  # some border-heavy ids
        scores = torch.rand(9, generator=gen)  # id 9 has no pixel
        masks = Masks2D(labels, scores)
        for frac, ratio in ((0.02, 0.7), (0.2, 0.5), (0.35, 0.3)):
            got = filter_masks(masks, min_score=0.4, border_frac=frac, max_border_ratio=ratio)
            want = filter_masks_naive(masks, 0.4, frac, ratio)
            assert torch.equal(got.labels, want.labels), trial
            assert torch.equal(got.scores, want.scores), trial


def test_empty_masks_give_empty_output():
    out = filter_masks(Masks2D(torch.zeros(4, 4, dtype=torch.int32), torch.zeros(0)))
    assert out.num_masks == 0 and out.labels.shape == (4, 4)


def test_bad_arguments_raise():
    masks = Masks2D(torch.zeros(4, 4, dtype=torch.int32), torch.zeros(0))
    with pytest.raises(InputError, match="expects Masks2D; got Tensor"):
        filter_masks(torch.zeros(4, 4, dtype=torch.int32))
    with pytest.raises(InputError, match=r"border_frac must be in \[0, 0.5\]; got 0.8"):
        filter_masks(masks, border_frac=0.8)
    with pytest.raises(InputError, match=r"max_border_ratio must be in \[0, 1\]"):
        filter_masks(masks, max_border_ratio=2.0)
