"""Core types: shape/dtype checks raise InputError naming what was expected and what came."""

import pickle

import pytest
import torch

from ovmap.data.types import Frame, GroundTruth, ListFrameSource, Masks2D, Scene
from ovmap.errors import InputError


def _frame(i=0, h=4, w=5, **kw):
    args = dict(
        rgb=torch.zeros(h, w, 3, dtype=torch.uint8),
        depth=torch.ones(h, w),
        K=torch.eye(3),
        cam_to_world=torch.eye(4),
        index=i,
    )
    args.update(kw)
    return Frame(**args)


def test_frame_defaults_and_checks():
    f = _frame(7)
    assert f.name == "000007" and f.image_size == (4, 5) and f.color_K is f.K
    with pytest.raises(InputError, match=r"depth must have shape \(\*, \*\); got \(4, 5, 1\)"):
        _frame(depth=torch.ones(4, 5, 1))
    with pytest.raises(InputError, match="rgb must be uint8; got float32"):
        _frame(rgb=torch.zeros(4, 5, 3))
    with pytest.raises(InputError, match="rgb_K"):
        _frame(rgb=torch.zeros(8, 10, 3, dtype=torch.uint8))
    ok = _frame(rgb=torch.zeros(8, 10, 3, dtype=torch.uint8), rgb_K=2 * torch.eye(3))
    assert ok.color_K[0, 0] == 2


def test_frame_source_is_lazy_and_indexable():
    made = []

    def make(i):
        made.append(i)
        return _frame(i)

    src = ListFrameSource(length=3, make=make)
    assert len(src) == 3 and made == []
    assert src[-1].index == 2 and made == [2]
    with pytest.raises(IndexError):
        src[3]
    assert [f.index for f in src] == [0, 1, 2]


def test_scene_checks():
    frames = ListFrameSource([_frame()])
    pts = torch.zeros(3, 3)
    cols = torch.zeros(3, 3, dtype=torch.uint8)
    s = Scene(
        "s",
        pts,
        cols,
        torch.tensor([[0, 1, 2]]),
        frames,
        GroundTruth(torch.tensor([0, 2001, 2001])),
    )
    assert s.num_points == 3 and s.gt.label_ids.tolist() == [0, 2, 2]
    assert pickle.loads(pickle.dumps(s)).num_points == 3
    with pytest.raises(InputError, match="empty"):
        Scene("s", torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.uint8), None, frames)
    with pytest.raises(InputError, match="faces index outside"):
        Scene("s", pts, cols, torch.tensor([[0, 1, 3]]), frames)
    with pytest.raises(
        InputError, match=r"gt\.instance_ids has 2 entries but the scene has 3 points"
    ):
        Scene("s", pts, cols, None, frames, GroundTruth(torch.tensor([0, 1])))


def test_masks2d_paint_and_checks():
    m = torch.zeros(3, 2, 2, dtype=torch.bool)
    m[0] = True
    m[1, 0, 0] = True
    m[2, 1, 1] = True
    masks = Masks2D.from_binary(m, torch.tensor([0.5, 0.9, 0.2]))
    assert masks.labels.tolist() == [[2, 1], [1, 1]]  # 0.9 beats 0.5; 0.2 loses to 0.5
    assert masks.to_binary().shape == (3, 2, 2)
    with pytest.raises(InputError, match="ids up to 3 but only 2 scores"):
        Masks2D(torch.tensor([[3]], dtype=torch.int32), torch.ones(2))


def test_subset_keeps_frame_identity_and_checks_range():
    src = ListFrameSource([_frame(i) for i in range(10)])
    sub = src.subset(range(0, 10, 3))
    assert len(sub) == 4 and [f.index for f in sub] == [0, 3, 6, 9]
    assert sub.poses().shape == (4, 4, 4)
    with pytest.raises(InputError, match="out of range"):
        src.subset([0, 10])
