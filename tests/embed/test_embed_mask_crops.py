"""The paper's best-view crops of the best 2D mask (``crop=mask_box`` / ``mask_box_masked``).

The oracles are loops over pixels written from our reading of the paper ("crops corresponding
to the g mask area"): they show consistency with that reading, not fidelity to a peer.
"""

from __future__ import annotations

import logging

import pytest
import torch
from test_embed_views import CountingFrames, _two_square_scene

from ovmap.data.types import Frame, Masks2D
from ovmap.embed.views import best_view_crops, label_boxes
from ovmap.errors import InputError
from ovmap.ops.image import resample_labels
from ovmap.segment2d.base import Segmenter
from ovmap.testing import upscale_color


class LabelSegmenter(Segmenter):
    """Masks from a function of the frame; counts calls per frame index and prepares."""

    name = "labels"

    def __init__(self, labels_of):
        self.labels_of = labels_of
        self.calls: dict[int, int] = {}
        self.prepared = 0

    def prepare(self, scene) -> None:
        self.prepared += 1

    def __call__(self, frame: Frame) -> Masks2D:
        self.calls[frame.index] = self.calls.get(frame.index, 0) + 1
        labels = self.labels_of(frame).to(torch.int32)
        m = int(labels.max()) if labels.numel() else 0
        return Masks2D(labels, torch.ones(m))

    def cache_key(self) -> str:
        return "labels()"


def _hand_labels(frame: Frame) -> torch.Tensor:
    """Mask 1: an L round the red square (rows 8..21, cols 9..22, less its top-right corner);
    mask 2: the green square; mask 3: a blob elsewhere."""
    lab = torch.zeros(frame.rgb.shape[:2], dtype=torch.int32)
    lab[8:22, 9:23] = 1
    lab[8:14, 17:23] = 0
    lab[30:40, 40:50] = 2
    lab[50:60, 2:6] = 3
    return lab


def _naive_box(labels: torch.Tensor, lab: int):
    """(x0, y0, x1, y1) of id ``lab``, row by row: the rows holding it, and in each its first
    and last column."""
    hits = [
        (v, row.index(lab), len(row) - 1 - row[::-1].index(lab))
        for v, row in enumerate(labels.tolist())
        if lab in row
    ]
    if not hits:
        return None
    return (
        min(h[1] for h in hits),
        hits[0][0],
        max(h[2] for h in hits) + 1,
        hits[-1][0] + 1,
    )


def _hand_scene(best_label):
    imap, frames = _two_square_scene()
    imap.best_label = torch.tensor(best_label)
    return imap, frames


def test_label_boxes_match_naive_loop():
    frame = _two_square_scene()[1][0]
    lab = _hand_labels(frame)
    boxes = label_boxes(lab, 4)
    assert boxes.shape == (5, 4)
    for i in range(1, 5):
        want = _naive_box(lab, i)
        got = tuple(boxes[i].tolist())
        assert got == want if want else got[2] <= got[0]
    with pytest.raises(InputError, match="labels must be"):
        label_boxes(lab[None], 4)


def test_mask_box_is_the_best_masks_box():
    imap, frames = _hand_scene([1, 2, -1])
    seg = LabelSegmenter(_hand_labels)
    vc = best_view_crops(imap, frames, levels=2, crop="mask_box", segmenter=seg)
    assert seg.calls == {0: 1}  # the one best frame, segmented once
    lab = _hand_labels(frames[0])
    assert vc.instance.tolist() == [0, 0, 1, 1]  # instance 2: behind the camera, no crop
    assert vc.boxes[0].tolist() == list(_naive_box(lab, 1)) == [9, 8, 23, 22]
    assert vc.boxes[2].tolist() == list(_naive_box(lab, 2)) == [40, 30, 50, 40]
    assert vc.boxes[1].tolist() == [8, 7, 24, 23]  # level 1: int(14 · 0.1) = 1 pixel more
    rgb = frames[0].rgb
    for crop, (x0, y0, x1, y1) in zip(vc.crops, vc.boxes.tolist()):
        assert torch.equal(crop, rgb[y0:y1, x0:x1])
    points = best_view_crops(imap, frames, levels=2, crop="points")
    assert points.boxes[0].tolist() == [10, 10, 20, 20]  # the points' box differs


def test_mask_box_masked_blanks_pixels_outside_the_mask():
    imap, frames = _hand_scene([1, 2, -1])
    vc = best_view_crops(
        imap, frames, levels=2, crop="mask_box_masked", segmenter=LabelSegmenter(_hand_labels)
    )
    lab, rgb = _hand_labels(frames[0]), frames[0].rgb
    plain = best_view_crops(
        imap, frames, levels=2, crop="mask_box", segmenter=LabelSegmenter(_hand_labels)
    )
    assert torch.equal(vc.boxes, plain.boxes)
    for crop, i, (x0, y0, x1, y1) in zip(vc.crops, vc.instance.tolist(), vc.boxes.tolist()):
        for v in range(y0, y1):
            for u in range(x0, x1):
                want = rgb[v, u] if lab[v, u] == i + 1 else torch.zeros(3, dtype=torch.uint8)
                assert torch.equal(crop[v - y0, u - x0], want)
    assert (vc.crops[0] == 0).any() and (vc.crops[0] == 200).any()


def test_unlabelled_and_absent_masks_fall_back_to_the_points_box(caplog):
    imap, frames = _hand_scene([-1, 7, -1])  # no best mask; a mask id the frame lacks
    seg = LabelSegmenter(_hand_labels)
    with caplog.at_level(logging.INFO, logger="ovmap.embed.views"):
        vc = best_view_crops(imap, frames, crop="mask_box", segmenter=seg)
    assert vc.boxes.tolist() == [[10, 10, 20, 20], [40, 30, 50, 40]]  # the points' boxes
    assert "2 of 3 instances have no best 2D mask" in caplog.text
    assert "the best 2D mask of 1 instances is not among their frame's masks" in caplog.text
    # without any best mask the segmenter is not needed (nor called)
    imap.best_label = torch.tensor([-1, -1, -1])
    assert best_view_crops(imap, frames, crop="mask_box").boxes.tolist() == vc.boxes.tolist()


def test_mask_crops_need_the_segmenter_and_a_known_crop():
    imap, frames = _hand_scene([1, 2, -1])
    with pytest.raises(InputError, match="needs the segmenter"):
        best_view_crops(imap, frames, crop="mask_box")
    with pytest.raises(InputError, match="crop must be one of"):
        best_view_crops(imap, frames, crop="box")


def _gt_labels(frame: Frame, ids: torch.Tensor) -> torch.Tensor:
    """The frame's GT instances as masks 1..K (dense GT index + 1) on the colour grid."""
    dense = torch.searchsorted(ids, frame.instance_ids) + 1
    dense[frame.instance_ids == 0] = 0
    if frame.rgb_K is None:
        return dense
    return resample_labels(dense, tuple(frame.rgb.shape[:2]), frame.K, frame.rgb_K)


@pytest.mark.parametrize("factor", [1, 2])
def test_mask_box_on_tiny_scene_reads_and_segments_each_best_frame_once(tiny, tiny_imap, factor):
    scene, _, ids = tiny
    if factor > 1:
        scene = upscale_color(scene, factor)
    imap = tiny_imap
    imap.best_label = torch.arange(1, imap.num_instances + 1)  # GT index + 1
    frames = CountingFrames(scene.frames)
    seg = LabelSegmenter(lambda f: _gt_labels(f, ids))
    vc = best_view_crops(imap, frames, crop="mask_box", segmenter=seg)
    best = set(imap.best_view.tolist())
    assert set(seg.calls) == best and set(seg.calls.values()) == {1}
    assert set(frames.loads) == best and set(frames.loads.values()) == {1}
    assert vc.instance.tolist() == sorted(
        range(imap.num_instances), key=lambda i: (int(imap.best_view[i]), i)
    )
    for i, f, box in zip(vc.instance.tolist(), vc.frame.tolist(), vc.boxes.tolist()):
        frame = scene.frames[f]
        assert tuple(box) == _naive_box(_gt_labels(frame, ids), i + 1)
        assert max(box[2], box[3]) <= max(frame.rgb.shape[:2])  # colour-grid boxes
