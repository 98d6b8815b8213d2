"""The paper's best-view crops by points (ovmap.embed.views) against naive loops and known geometry.

The released extractor (``views=topk``) is tested in test_embed_topk.py, the mask crops in
test_embed_mask_crops.py.
"""

from __future__ import annotations

import pytest
import torch

from ovmap.data.types import Frame, FrameSource, ListFrameSource
from ovmap.embed.views import best_view_crops, view_crops
from ovmap.errors import InputError
from ovmap.map import InstanceMap


class CountingFrames(FrameSource):
    """A frame source that counts how often each frame is read."""

    def __init__(self, source: FrameSource):
        self.source = source
        self.loads: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self.source)

    def load(self, i: int) -> Frame:
        self.loads[i] = self.loads.get(i, 0) + 1
        return self.source.load(i)


def _naive_visible(points: torch.Tensor, frame: Frame, tol: float) -> torch.Tensor:
    """Visibility of points in one frame by explicit pinhole math (no project_to_cameras)."""
    T = frame.cam_to_world.double()
    cam = (points.double() - T[:3, 3]) @ T[:3, :3]  # R^T (p - t)
    z = cam[:, 2]

    def pix(K):
        K = K.double()
        u = K[0, 0] * cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        return torch.round(u).long(), torch.round(v).long()

    hc, wc = frame.rgb.shape[:2]
    u, v = pix(frame.color_K)
    vis = (z > 0) & (u >= 0) & (u < wc) & (v >= 0) & (v < hc)
    h, w = frame.depth.shape
    ud, vd = pix(frame.K)
    inside = (z > 0) & (ud >= 0) & (ud < w) & (vd >= 0) & (vd < h)
    d = torch.zeros_like(z)
    d[inside] = frame.depth[vd[inside], ud[inside]].double()
    return vis & ~(inside & (d > 0) & (z > d + tol))


def test_best_view_crops_lie_where_the_object_projects(tiny, tiny_imap):
    scene, _, ids = tiny
    frames = CountingFrames(scene.frames)
    vc = best_view_crops(tiny_imap, frames, levels=3, expand=0.1)
    assert all(n == 1 for n in frames.loads.values())
    assert set(frames.loads) == set(tiny_imap.best_view.tolist())
    assert len(vc.crops) == 3 * tiny_imap.num_instances  # every GT object is visible in its view
    for crop, i, f, lev, box in zip(vc.crops, vc.instance, vc.frame, vc.level, vc.boxes):
        i, f, lev = int(i), int(f), int(lev)
        assert f == int(tiny_imap.best_view[i])
        x0, y0, x1, y1 = box.tolist()
        assert crop.shape == (y1 - y0, x1 - x0, 3) and crop.dtype == torch.uint8
        frame = scene.frames[f]
        assert torch.equal(crop, frame.rgb[y0:y1, x0:x1])
        gt = frame.instance_ids == ids[i]  # colour and depth share a size in tiny scenes
        inside = gt[y0:y1, x0:x1].sum()
        if lev == 0:
            # most of the object's GT pixels lie in its level-0 box
            assert inside >= 0.9 * gt.sum()
    # levels grow monotonically
    b = vc.boxes.reshape(-1, 3, 4)
    assert (b[:, 1:, :2] <= b[:, :-1, :2]).all() and (b[:, 1:, 2:] >= b[:, :-1, 2:]).all()


def _two_square_scene():
    """A 64×64 frame, red square (rows/cols 10..19), green square (rows 30..39, cols 40..49)
    on a plane at z = 2; instance 0 = red, 1 = green, 2 = behind the camera."""
    f, c, z = 50.0, 31.5, 2.0
    K = torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]])
    rgb = torch.zeros((64, 64, 3), dtype=torch.uint8)
    rgb[10:20, 10:20] = torch.tensor([200, 0, 0], dtype=torch.uint8)
    rgb[30:40, 40:50] = torch.tensor([0, 180, 0], dtype=torch.uint8)
    frame = Frame(rgb, torch.full((64, 64), z), K, torch.eye(4), index=0)

    def plane(r0, c0):
        v, u = torch.meshgrid(
            torch.arange(r0, r0 + 10.0), torch.arange(c0, c0 + 10.0), indexing="ij"
        )
        x, y = (u.reshape(-1) - c) * z / f, (v.reshape(-1) - c) * z / f
        return torch.stack([x, y, torch.full_like(x, z)], 1)

    pts = torch.cat([plane(10, 10), plane(30, 40), torch.tensor([[0.0, 0.0, -1.0]] * 10)])
    pid = torch.cat([torch.zeros(100), torch.ones(100), torch.full((10,), 2)]).long()
    imap = InstanceMap(
        "squares",
        pts,
        torch.zeros((len(pts), 3), dtype=torch.uint8),
        pid,
        torch.ones(3),
        best_view=torch.tensor([0, 0, 0]),
    )
    return imap, ListFrameSource([frame])


def test_crop_boxes_are_exact_on_known_geometry():
    imap, frames = _two_square_scene()
    vc = best_view_crops(imap, frames, levels=2, expand=0.1)
    assert vc.instance.tolist() == [0, 0, 1, 1]  # instance 2 is behind the camera: no crop
    assert vc.boxes.tolist() == [
        [10, 10, 20, 20],
        [9, 9, 21, 21],
        [40, 30, 50, 40],
        [39, 29, 51, 41],
    ]
    assert (vc.crops[0] == torch.tensor([200, 0, 0], dtype=torch.uint8)).all()


def test_depth_test_hides_occluded_points():
    imap, frames = _two_square_scene()
    frame = frames[0]
    frame.depth[10:20, 10:20] = 1.0  # something in front of the red square
    assert best_view_crops(imap, frames).instance.tolist() == [1]
    assert best_view_crops(imap, frames, depth_tolerance=None).instance.tolist() == [0, 1]


def test_view_crops_subset_and_errors(tiny, tiny_imap):
    scene, _, _ = tiny
    vc = best_view_crops(tiny_imap, scene.frames, instance_ids=torch.tensor([3, 5]))
    assert sorted(vc.instance.tolist()) == [3, 5]
    with pytest.raises(InputError, match="< 20 frames"):
        view_crops(tiny_imap, scene.frames, torch.full((tiny_imap.num_instances, 1), 20))
    with pytest.raises(InputError, match="levels"):
        best_view_crops(tiny_imap, scene.frames, levels=0)
    none = InstanceMap(
        "x", tiny_imap.points, tiny_imap.colors, tiny_imap.point_instance, tiny_imap.scores
    )  # best_view unknown (-1)
    assert len(best_view_crops(none, scene.frames).crops) == 0


def test_upscaled_colour_gives_scaled_boxes(tiny, tiny_imap):
    from ovmap.testing import upscale_color

    scene, _, _ = tiny
    big = upscale_color(scene, 3)
    f0, b0 = scene.frames[0], big.frames[0]
    assert b0.rgb.shape[:2] == (3 * f0.rgb.shape[0], 3 * f0.rgb.shape[1])
    assert torch.equal(b0.rgb[1::3, 1::3], f0.rgb) and torch.equal(b0.depth, f0.depth)
    small = best_view_crops(tiny_imap, scene.frames, depth_tolerance=None)
    large = best_view_crops(tiny_imap, big.frames, depth_tolerance=None)
    assert torch.equal(small.instance, large.instance)
    # each point lands in the 3×3 block of its small pixel (x1 / y1 are exclusive)
    assert torch.equal(large.boxes[:, :2] // 3, small.boxes[:, :2])
    assert torch.equal((large.boxes[:, 2:] - 1) // 3, small.boxes[:, 2:] - 1)
    assert (
        large.boxes[:, 2:] - large.boxes[:, :2] > 2 * (small.boxes[:, 2:] - small.boxes[:, :2])
    ).all()


def test_point_boxes_match_naive_visibility(tiny, tiny_imap):
    """The points' box is the box of the points ``_naive_visible`` finds (consistency with our
    own reading of the rule, not fidelity to a peer)."""
    scene, _, _ = tiny
    vc = best_view_crops(tiny_imap, scene.frames, min_points=1)
    for i, f, box in zip(vc.instance.tolist(), vc.frame.tolist(), vc.boxes.tolist()):
        frame = scene.frames[f]
        pts = tiny_imap.points[tiny_imap.point_instance == i]
        vis = _naive_visible(pts, frame, 0.25)
        T = frame.cam_to_world.double()
        cam = (pts[vis].double() - T[:3, 3]) @ T[:3, :3]
        K = frame.color_K.double()
        u = torch.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).long()
        v = torch.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).long()
        assert box == [int(u.min()), int(v.min()), int(u.max()) + 1, int(v.max()) + 1]
