"""The released extractor (``views=topk``): visibility, ranking, crops and SAM re-masking.

The oracles here are naive loops written from our reading of OpenMask3D's ``FeaturesExtractor``
(as OV-MAP's release ships it): they show that the vectorised code is consistent with that
reading, not that it reproduces the release's outputs.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from test_embed_views import CountingFrames

from ovmap.data.types import Frame, ListFrameSource
from ovmap.embed.remask import PointPromptMasker, load_point_masker
from ovmap.embed.views import (
    _level_crops,
    pixel_footprints,
    topk_view_crops,
    topk_views,
    visible_pixels,
)
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.testing import upscale_color

F, C, Z = 50.0, 31.5, 2.0  # the hand-made camera: 64×64, focal 50, depth 2 m
K64 = torch.tensor([[F, 0, C], [0, F, C], [0, 0, 1]])


def _naive_pixels(imap: InstanceMap, frame: Frame, tol: float) -> dict[int, set]:
    """Per instance, the set of (u, v) depth pixels of its visible points, point by point:
    pixel = int() of the projection (truncation, as numpy's cast in the release), inside the
    depth image, z > 0, valid depth d and |d − z| <= tol."""
    T = frame.cam_to_world.double()
    cam = ((imap.points.double() - T[:3, 3]) @ T[:3, :3]).tolist()  # R^T (p - t)
    (fx, _, cx), (_, fy, cy), _ = frame.K.double().tolist()
    h, w = frame.depth.shape
    depth = frame.depth.double().tolist()
    out: dict[int, set] = {}
    for (x, y, z), i in zip(cam, imap.point_instance.tolist()):
        if i < 0 or z <= 0:
            continue
        u, v = math.trunc(fx * x / z + cx), math.trunc(fy * y / z + cy)
        if not (0 <= u < w and 0 <= v < h):
            continue
        d = depth[v][u]
        if d > 0 and abs(d - z) <= tol:
            out.setdefault(i, set()).add((u, v))
    return out


def _naive_topk(counts: torch.Tensor, k: int) -> list[list[int]]:
    """Per instance, frames by descending count then ascending index; -1 for unseen."""
    t = counts.shape[1]
    out = []
    for row in counts.tolist():
        ranked = sorted(range(t), key=lambda f: (-row[f], f))[:k]
        out.append([f if row[f] > 0 else -1 for f in ranked] + [-1] * (k - len(ranked)))
    return out


def _naive_level_boxes(box, levels, ratio, height, width):
    """OpenMask3D's mask2box_multi_level, level by level, as its text reads."""
    x1, y1, x2, y2 = box
    out = []
    for level in range(levels):
        if level == 0:
            out.append((x1, y1, x2, y2))
            continue
        x_exp = int(abs(x2 - x1) * ratio) * level
        y_exp = int(abs(y2 - y1) * ratio) * level
        out.append(
            (
                max(0, x1 - x_exp),
                max(0, y1 - y_exp),
                min(width, x2 + x_exp),
                min(height, y2 + y_exp),
            )
        )
    return out


@pytest.fixture(scope="module")
def holed(tiny):
    """Every 25th point of the tiny GT map and the tiny frames with depth holes (0) punched in."""
    scene, _, ids = tiny
    keep = torch.arange(scene.points.shape[0]) % 25 == 0
    imap = InstanceMap(
        "sub",
        scene.points[keep],
        scene.colors[keep],
        torch.searchsorted(ids, scene.gt.instance_ids)[keep],
        torch.ones(len(ids)),
    )
    frames = []
    for t in range(len(scene.frames)):
        f = scene.frames[t]
        depth = f.depth.clone()
        depth[::3, ::2] = 0
        depth[40:90, 100:200] = 0
        frames.append(Frame(f.rgb, depth, f.K, f.cam_to_world, f.index, f.name, f.rgb_K))
    return imap, ListFrameSource(frames)


def _grid_points(rows, cols, z, per_pixel=1):
    """Points projecting (through K64 at the origin) to a quarter-pixel inside each depth pixel
    (u, v) of ``rows`` × ``cols``, ``per_pixel`` of them each, at depth ``z``."""
    pts = []
    for v in rows:
        for u in cols:
            for j in range(per_pixel):
                du = 0.2 + 0.6 * j / max(per_pixel, 1)
                x, y = (u + du - C) * z / F, (v + 0.25 - C) * z / F
                pts.append([x, y, z])
    return torch.tensor(pts, dtype=torch.float32)


def _imap(parts) -> InstanceMap:
    pts = torch.cat(parts)
    pid = torch.cat([torch.full((len(p),), i) for i, p in enumerate(parts)]).long()
    n = len(parts)
    return InstanceMap(
        "hand", pts, torch.zeros((len(pts), 3), dtype=torch.uint8), pid, torch.ones(n)
    )


def _frame(depth, index=0, rgb=None):
    rgb = torch.zeros((64, 64, 3), dtype=torch.uint8) if rgb is None else rgb
    return Frame(rgb, depth, K64, torch.eye(4), index=index)


def test_visibility_is_two_sided_and_blind_on_holes():
    depth = torch.full((64, 64), Z)
    depth[0:5] = 0  # a hole
    rows, cols = range(10, 14), range(10, 14)
    imap = _imap(
        [
            _grid_points(rows, cols, Z),  # on the surface: visible
            _grid_points(rows, range(20, 24), Z - 0.5),  # 0.5 m in front: not within 0.3
            _grid_points(rows, range(30, 34), Z + 0.2),  # 0.2 m behind: within 0.3
            _grid_points(range(0, 4), cols, 0.1),  # on the hole, 0.1 m away (the release: seen)
            -_grid_points(rows, cols, Z),  # behind the camera
        ]
    )
    frame = _frame(depth)
    vp = visible_pixels(
        imap.points, imap.point_instance, 5, depth[None], K64, torch.eye(4)[None], 0.3
    )
    assert vp.counts.tolist() == [[16, 0, 16, 0, 0]]
    naive = _naive_pixels(imap, frame, 0.3)
    assert {i: len(s) for i, s in naive.items()} == {0: 16, 2: 16}
    got = {(int(i), int(p) % 64, int(p) // 64) for i, p in zip(vp.instance, vp.pixel)}
    assert got == {(i, u, v) for i, s in naive.items() for u, v in s}
    wide = visible_pixels(
        imap.points, imap.point_instance, 5, depth[None], K64, torch.eye(4)[None], 0.6
    )
    assert wide.counts.tolist() == [[16, 16, 16, 0, 0]]


def test_visible_pixels_match_naive_loop_with_holes(holed):
    imap, frames = holed
    kk = imap.num_instances
    for t in (0, 6, 13):
        f = frames[t]
        vp = visible_pixels(
            imap.points, imap.point_instance, kk, f.depth[None], f.K, f.cam_to_world[None], 0.3
        )
        naive = _naive_pixels(imap, f, 0.3)
        w = f.depth.shape[1]
        got: dict[int, set] = {}
        for i, p in zip(vp.instance.tolist(), vp.pixel.tolist()):
            got.setdefault(i, set()).add((p % w, p // w))
        assert got == naive
        assert vp.counts[0].tolist() == [len(naive.get(i, ())) for i in range(kk)]
        assert (vp.frame == 0).all()
        key = (vp.instance * w * 1000 + vp.pixel).tolist()
        assert key == sorted(set(key))  # unique, sorted by (instance, pixel)


def test_topk_views_match_naive_loop(holed):
    imap, frames = holed
    counting = CountingFrames(frames)
    got = topk_views(imap, counting, k=5, batch_size=7)
    assert set(counting.loads.values()) == {1} and len(counting.loads) == len(frames)
    counts = torch.tensor(
        [
            [len(_naive_pixels(imap, frames[t], 0.3).get(i, ())) for t in range(len(frames))]
            for i in range(imap.num_instances)
        ]
    )
    assert got.tolist() == _naive_topk(counts, 5)
    assert (got == -1).any()  # some objects are seen by fewer than 5 frames
    assert topk_views(imap, frames, k=30).shape == (imap.num_instances, 30)


def test_ranking_counts_distinct_pixels_not_points():
    # 100 points on 4 pixels, or 10 points on 10 pixels: the second view wins.
    dense = _grid_points(range(10, 12), range(10, 12), Z, per_pixel=25)
    spread = _grid_points(range(30, 31), range(30, 40), Z)
    imap = _imap([torch.cat([dense, spread])])
    hide_spread, hide_dense = torch.full((64, 64), Z), torch.full((64, 64), Z)
    hide_spread[30, 30:40] = 0
    hide_dense[10:12, 10:12] = 0
    frames = ListFrameSource([_frame(hide_spread, 0), _frame(hide_dense, 1)])
    assert topk_views(imap, frames, k=2).tolist() == [[1, 0]]


def test_ties_go_to_the_lower_frame_index():
    imap = _imap([_grid_points(range(10, 14), range(10, 14), Z)])
    depth = torch.full((64, 64), Z)
    same = ListFrameSource([_frame(depth, i) for i in range(4)])
    assert topk_views(imap, same, k=3).tolist() == [[0, 1, 2]]
    got = topk_view_crops(imap, same, k=2, levels=1, batch_size=1)
    assert got.frame.tolist() == [0, 1]
    with pytest.raises(InputError, match="k must be"):
        topk_view_crops(imap, same, k=0)
    with pytest.raises(InputError, match="levels must be"):
        topk_view_crops(imap, same, levels=0)


@pytest.mark.parametrize(
    "box", [(10, 12, 30, 20), (0, 0, 40, 30), (1, 2, 4, 29), (35, 25, 40, 30), (5, 5, 15, 6)]
)
@pytest.mark.parametrize("ratio", [0.1, 0.25])
def test_multi_level_boxes_match_naive_formula(box, ratio):
    rgb = torch.randint(
        0, 256, (30, 40, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    got = _level_crops(rgb, box, 4, ratio)
    assert [b for _, b, _ in got] == _naive_level_boxes(box, 4, ratio, 30, 40)
    for _, (x0, y0, x1, y1), crop in got:
        assert torch.equal(crop, rgb[y0:y1, x0:x1])
        assert crop.untyped_storage().data_ptr() != rgb.untyped_storage().data_ptr()
    assert [lev for lev, _, _ in got] == [0, 1, 2, 3]


def test_footprints_on_an_upscaled_colour_grid(tiny):
    scene, _, _ = tiny
    f = upscale_color(scene, 2).frames[0]
    fp = pixel_footprints(f)
    h, w = f.depth.shape
    u, v = torch.arange(h * w) % w, torch.arange(h * w) // w
    # pixel repetition: depth pixel (u, v) is colour pixels 2u..2u+1 × 2v..2v+1
    assert torch.equal(fp, torch.stack([2 * u, 2 * v, 2 * u + 2, 2 * v + 2], 1))
    same = pixel_footprints(scene.frames[0])
    assert torch.equal(same, torch.stack([u, v, u + 1, v + 1], 1))


@pytest.mark.parametrize("factor", [1, 2])
def test_topk_crops_without_sam_are_the_pixels_box(holed, factor):
    imap, frames = holed
    scene_frames = frames
    if factor > 1:
        from ovmap.data.types import Scene

        scene_frames = upscale_color(
            Scene("h", imap.points, imap.colors, None, frames), factor
        ).frames
    counting = CountingFrames(scene_frames)
    got = topk_view_crops(imap, counting, k=3, levels=2, batch_size=4)
    assert set(counting.loads.values()) == {1}
    views = topk_views(imap, frames, k=3)
    want = sorted((f, i) for i, row in enumerate(views.tolist()) for f in row if f >= 0)
    assert sorted(set(zip(got.frame.tolist(), got.instance.tolist()))) == want
    naive: dict[int, dict] = {}
    for f, i, lev, box, crop in zip(got.frame, got.instance, got.level, got.boxes, got.crops):
        f, i, lev = int(f), int(i), int(lev)
        if f not in naive:
            naive[f] = _naive_pixels(imap, frames[f], 0.3)
        pix = naive[f][i]
        us, vs = [u for u, _ in pix], [v for _, v in pix]
        s = factor
        level0 = (s * min(us), s * min(vs), s * max(us) + s, s * max(vs) + s)
        hc, wc = scene_frames[f].rgb.shape[:2]
        assert tuple(box.tolist()) == _naive_level_boxes(level0, 2, 0.1, hc, wc)[lev]
        x0, y0, x1, y1 = box.tolist()
        assert torch.equal(crop, scene_frames[f].rgb[y0:y1, x0:x1])
    for b in (1, 20):  # the cut window does not change the crops
        other = topk_view_crops(imap, scene_frames, k=3, levels=2, batch_size=b)
        assert torch.equal(other.boxes, got.boxes) and torch.equal(other.frame, got.frame)


def test_topk_view_crops_cut_only_views_that_outlive_the_window(holed):
    imap, frames = holed
    calls = []

    def shrink(crop):
        calls.append(crop.shape)
        return crop

    t = len(frames)
    kw = dict(k=2, levels=2)
    want = topk_view_crops(imap, frames, **kw)
    # A window as long as the scene: every pushed-out view is dropped before it is cut.
    whole = topk_view_crops(imap, frames, batch_size=t, shrink=shrink, **kw)
    assert len(calls) == len(whole.crops) == len(want.crops)
    assert all(torch.equal(a, b) for a, b in zip(whole.crops, want.crops))
    # A one-frame window cuts more (views later pushed out), yet returns the same crops.
    calls.clear()
    short = topk_view_crops(imap, frames, batch_size=1, shrink=shrink, **kw)
    assert len(calls) > len(short.crops)
    assert torch.equal(short.boxes, want.boxes) and torch.equal(short.frame, want.frame)


class FakePredictor:
    """``SamPredictor``'s interface: records images and prompts; each call's mask is the box
    around its prompts grown by 2 pixels, its score cycles through ``scores``."""

    def __init__(self, scores=(0.2, 0.9, 0.5), empty=False):
        self.scores, self.empty = scores, empty
        self.images: list[tuple] = []
        self.prompts: list[np.ndarray] = []
        self.masks: list[np.ndarray] = []

    def set_image(self, image: np.ndarray) -> None:
        assert image.dtype == np.uint8 and image.ndim == 3
        self.image_shape = image.shape[:2]
        self.images.append(image.shape)

    def predict(self, point_coords, point_labels, multimask_output):
        assert not multimask_output and (point_labels == 1).all()
        assert point_coords.shape == (len(point_labels), 2)
        self.prompts.append(point_coords.copy())
        h, w = self.image_shape
        mask = np.zeros((1, h, w), bool)
        if not self.empty:
            x0, y0 = np.floor(point_coords.min(0)).astype(int) - 2
            x1, y1 = np.ceil(point_coords.max(0)).astype(int) + 3
            mask[0, max(y0, 0) : y1, max(x0, 0) : x1] = True
        self.masks.append(mask[0])
        score = self.scores[(len(self.prompts) - 1) % len(self.scores)]
        return mask, np.array([score]), None


def _two_instance_scene(factor: int):
    """Two 6×6-pixel patches on the plane z = 2 in one 64×64 depth frame; colour ``factor``×."""
    from ovmap.data.types import Scene

    imap = _imap(
        [
            _grid_points(range(10, 16), range(10, 16), Z),
            _grid_points(range(30, 36), range(40, 46), Z),
        ]
    )
    frames = ListFrameSource([_frame(torch.full((64, 64), Z)), _frame(torch.full((64, 64), Z), 1)])
    scene = Scene("two", imap.points, imap.colors, None, frames)
    return imap, upscale_color(scene, factor).frames if factor > 1 else frames


@pytest.mark.parametrize("factor", [1, 2])
def test_sam_prompts_land_on_the_colour_image_where_the_points_are(factor):
    imap, frames = _two_instance_scene(factor)
    fake = FakePredictor()
    masker = PointPromptMasker(fake, rounds=3, points=5, seed=7)
    got = topk_view_crops(imap, frames, k=2, levels=1, masker=masker)
    assert fake.images == [(64 * factor, 64 * factor, 3)] * 2  # each frame embedded once
    assert len(fake.prompts) == 2 * 2 * 3  # 2 frames × 2 instances × 3 rounds
    patches = [((10, 16), (10, 16)), ((40, 46), (30, 36))]  # (u range, v range) in depth
    s = factor
    for r, p in enumerate(fake.prompts):
        (u0, u1), (v0, v1) = patches[(r // 3) % 2]
        assert p.shape == (5, 2)
        # each prompt is the centre of a depth pixel's colour footprint: s·u + (s − 1)/2
        u, v = (p[:, 0] - (s - 1) / 2) / s, (p[:, 1] - (s - 1) / 2) / s
        assert np.allclose(u, np.round(u)) and np.allclose(v, np.round(v))
        assert ((u >= u0) & (u < u1) & (v >= v0) & (v < v1)).all()
        assert len({tuple(q) for q in p.tolist()}) == 5  # drawn without repeats
    # the best-scored round (0.9, the second) gives each view's box
    for j, box in enumerate(got.boxes.tolist()):
        mask = torch.from_numpy(fake.masks[3 * j + 1])
        cols, rows = torch.nonzero(mask.any(0)).squeeze(1), torch.nonzero(mask.any(1)).squeeze(1)
        assert box == [int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1]


def test_sam_draws_are_reproducible_and_seeded_per_view():
    imap, frames = _two_instance_scene(2)

    def prompts(seed, batch_size=8):
        fake = FakePredictor()
        masker = PointPromptMasker(fake, rounds=4, points=3, seed=seed)
        topk_view_crops(imap, frames, k=2, levels=1, masker=masker, batch_size=batch_size)
        return [p.tolist() for p in fake.prompts]

    first = prompts(0)
    assert prompts(0) == first and prompts(0, batch_size=1) == first
    assert prompts(1) != first
    # a view's draws depend on (seed, frame, instance) only: the release's cumulative shuffle
    rng = np.random.default_rng([0, 0, 1])  # frame 0, instance 1: the fifth prompt set
    order = np.arange(36)
    rng.shuffle(order)
    u, v = 40 + order[:3] % 6, 30 + order[:3] // 6  # its 6×6 pixels in (v, u) order
    assert first[4] == np.stack([2 * u + 0.5, 2 * v + 0.5], 1).tolist()


def test_sam_without_a_mask_falls_back_to_the_pixels_box(caplog):
    imap, frames = _two_instance_scene(1)
    plain = topk_view_crops(imap, frames, k=1, levels=1)
    fake = FakePredictor(empty=True)
    with caplog.at_level(logging.INFO, logger="ovmap.embed.views"):
        got = topk_view_crops(imap, frames, k=1, levels=1, masker=PointPromptMasker(fake, 2, 5))
    assert torch.equal(got.boxes, plain.boxes)
    assert plain.boxes.tolist() == [[10, 10, 16, 16], [40, 30, 46, 36]]
    assert "SAM gave no mask in 2 views" in caplog.text


def test_tiny_random_sam_remasks_reproducibly(tiny_sam):
    imap, frames = _two_instance_scene(2)
    masker = PointPromptMasker(tiny_sam, rounds=2, points=5, seed=0)
    a = topk_view_crops(imap, frames, k=1, levels=2, masker=masker)
    b = topk_view_crops(imap, frames, k=1, levels=2, masker=masker)
    assert a.instance.tolist() == [0, 0, 1, 1]
    assert torch.equal(a.boxes, b.boxes)
    assert all(torch.equal(x, y) for x, y in zip(a.crops, b.crops))


def test_masker_arguments_and_loader():
    assert load_point_masker(checkpoint=None) is None  # no SAM: the pixels' box
    with pytest.raises(InputError, match="checkpoint not found"):
        load_point_masker(checkpoint="/nonexistent/sam_vit_h.pth")
    with pytest.raises(
        InputError, match=r"embed.sam.model_type must be one of vit_h, vit_l, vit_b"
    ):
        load_point_masker(model_type="vit_x")
    with pytest.raises(InputError, match="rounds and points"):
        load_point_masker(rounds=0)
    with pytest.raises(InputError, match="prompt sets"):
        PointPromptMasker(FakePredictor())(torch.zeros(4, 4, 3, dtype=torch.uint8), [], [(0, 0)])
