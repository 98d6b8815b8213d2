"""The SAM adapter: the reference filters on hand-made masks, errors, and a random-weight model."""

import numpy as np
import pytest
import torch

from ovmap.data.types import Frame
from ovmap.errors import InputError
from ovmap.segment2d.sam import SamSegmenter, masks_from_records


def _rec(seg, score):
    return {"segmentation": seg, "predicted_iou": score}


def test_filters_on_hand_made_masks():
    h, w = 100, 100
    centre = np.zeros((h, w), bool)
    centre[30:60, 30:60] = True
    inner = np.zeros((h, w), bool)
    inner[40:50, 40:50] = True
    border = np.zeros((h, w), bool)
    border[0:2, :] = True  # entirely inside the 2 % border band
    low = np.zeros((h, w), bool)
    low[70:90, 70:90] = True
    m = masks_from_records(
        [_rec(centre, 0.8), _rec(inner, 0.95), _rec(border, 0.99), _rec(low, 0.5)], (h, w)
    )
    assert m.num_masks == 2  # border and low-score masks dropped
    assert m.scores.tolist() == pytest.approx([0.95, 0.8])  # ids by descending score
    assert int((m.labels == 1).sum()) == 100  # the better-scored inner mask wins its pixels
    assert int((m.labels == 2).sum()) == 900 - 100
    empty = masks_from_records([], (h, w))
    assert empty.num_masks == 0 and empty.labels.shape == (h, w)


def test_errors():
    with pytest.raises(InputError, match="needs a local checkpoint"):
        SamSegmenter()
    with pytest.raises(InputError, match="checkpoint not found"):
        SamSegmenter(checkpoint="/nonexistent/sam_vit_h.pth")
    with pytest.raises(
        InputError, match=r"segmenter.model_type must be one of vit_h, vit_l, vit_b"
    ):
        SamSegmenter(model_type="vit_x", random_weights=True)


def _tiny_sam(device: str = "cpu") -> SamSegmenter:
    """A random-weight ViT-B SAM sampling 2×2 points, every mask kept."""
    return SamSegmenter(
        model_type="vit_b",
        random_weights=True,
        points_per_side=2,
        points_per_batch=4,
        pred_iou_thresh=0.0,
        stability_score_thresh=0.0,
        min_score=0.0,
        device=device,
    )


def _random_frame() -> Frame:
    rgb = (torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8)
    return Frame(rgb, torch.ones(48, 64), torch.eye(3), torch.eye(4), 0)


@pytest.mark.slow
def test_random_weight_model_runs_on_a_small_image():
    seg = _tiny_sam()
    masks = seg(_random_frame())
    assert masks.labels.shape == (48, 64) and masks.labels.dtype == torch.int32
    assert "vit_b" in seg.cache_key()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_random_weight_model_runs_on_cuda():
    masks = _tiny_sam("cuda")(_random_frame())
    assert masks.labels.shape == (48, 64) and masks.labels.device.type == "cpu"


def test_predicted_iou_above_one_is_clamped_after_ordering():
    h, w = 20, 20
    a, b = np.zeros((h, w), bool), np.zeros((h, w), bool)
    a[5:10, 5:10] = True
    b[12:18, 12:18] = True
    m = masks_from_records([_rec(a, 1.01), _rec(b, 1.03)], (h, w), border_frac=0.0)
    assert m.scores.tolist() == [1.0, 1.0]
    assert bool((m.labels[12:18, 12:18] == 1).all())  # 1.03 > 1.01 still decides the order
