"""ovmap.view.page and ovmap.view.source: what the viewer's page shows, without a server."""

import json

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from ovmap.compare import FALSE_POSITIVE_COLOR, MISSED_COLOR
from ovmap.errors import InputError
from ovmap.live.folder import LATEST
from ovmap.live.mapper import gt_on
from ovmap.map import InstanceMap
from ovmap.synthetic import make_synthetic_scene
from ovmap.view.page import (
    COLOR_MODES,
    NO_INSTANCES,
    ViewData,
    best_view_crop,
    frustum_pose,
    hits_markdown,
    instance_rows,
    pick_instance,
    point_colors,
    rows_markdown,
    visible_points,
)
from ovmap.view.source import ViewSource
from ovmap.viz import instance_palette


@pytest.fixture(scope="module")
def scene():
    return make_synthetic_scene("tiny", seed=0)


_BEST: dict = {}


def _map_of(scene, drop: int = 1, scores=None) -> InstanceMap:
    """A map made from the GT: every counted instance but one (``drop``: missed), plus the
    floor split off as an extra instance, best views where the instance is most visible."""
    gt = scene.gt.instance_ids
    ids = torch.unique(gt[gt >= 2000])
    ids = ids[torch.isin(ids // 1000, torch.tensor([1, 3]), invert=True)]
    pi = torch.full_like(gt, -1)
    for k, g in enumerate(ids.tolist()):
        if k != drop:
            pi[gt == g] = k
    k = ids.numel()
    pi[(gt // 1000) == 3] = k  # the floor: void for ScanNet200's class-agnostic protocol
    if scene.name not in _BEST:  # the frames render on each read: once per module
        frame_ids = [scene.frames[i].instance_ids for i in range(len(scene.frames))]
        _BEST[scene.name] = torch.tensor(
            [int(np.argmax([int((f == g).sum()) for f in frame_ids])) for g in ids.tolist()] + [0]
        )
    best = _BEST[scene.name]
    scores = torch.linspace(1.0, 0.1, k + 1) if scores is None else scores
    return InstanceMap(scene.name, scene.points, scene.colors, pi, scores, best_view=best)


def test_colour_modes(scene):
    imap = _map_of(scene)
    view = ViewData.of(imap, scene.gt.instance_ids, frames=scene.frames)
    c = view.comparison
    assert int(c.missed.sum()) == 1  # the one dropped
    assert c.num_matched == c.gt_ids.numel() - 1
    for mode in COLOR_MODES:
        colors, note = point_colors(view, mode)
        assert colors.shape == (imap.points.shape[0], 3) and colors.dtype == np.uint8
        assert (note != "") == (mode == "semantic")  # no labels: semantic falls back to RGB
    errors, _ = point_colors(view, "errors")
    gt, _ = point_colors(view, "ground truth")
    matched = imap.point_instance == 0
    assert (errors[matched.numpy()] == gt[matched.numpy()]).all()  # a pair: one colour
    missed = (scene.gt.instance_ids == c.gt_ids[c.missed][0]).numpy()
    assert (gt[missed] == MISSED_COLOR).all()
    inst, _ = point_colors(view, "instance")
    assert (inst == instance_palette(imap.point_instance).numpy()).all()
    rgb, _ = point_colors(view, "rgb")
    assert (rgb == scene.colors.numpy()).all()
    with pytest.raises(InputError, match="colour mode"):
        point_colors(view, "heat")
    bare = ViewData.of(imap)
    colors, note = point_colors(bare, "errors")
    assert "no ground truth" in note and (colors == scene.colors.numpy()).all()


def test_semantic_colours_follow_the_labels(scene):
    imap = _map_of(scene)
    k = imap.num_instances
    labels = torch.tensor([5] * (k // 2) + [7] * (k - k // 2))
    view = ViewData.of(imap, labels=labels, class_names={5: "chair", 7: "bed"})
    colors, note = point_colors(view, "semantic")
    assert note == ""
    a, b = imap.point_instance == 0, imap.point_instance == k - 1
    assert len({tuple(x) for x in colors[a.numpy()]}) == 1
    assert tuple(colors[a.numpy()][0]) != tuple(colors[b.numpy()][0])
    rows = instance_rows(view)
    assert rows[0].label == "chair" and rows[-1].label == "bed"


def test_score_filter_rows_and_table(scene):
    imap = _map_of(scene)
    view = ViewData.of(imap, scene.gt.instance_ids)
    keep = visible_points(view, 0.5)
    low = (imap.scores < 0.5).nonzero().squeeze(1)
    assert not keep[torch.isin(imap.point_instance, low).numpy()].any()
    assert keep[(imap.point_instance < 0).numpy()].all()
    rows = instance_rows(view)
    assert [r.instance for r in rows] == list(range(imap.num_instances))
    assert rows[0].iou == pytest.approx(1.0) and rows[0].status.startswith("matched GT")
    assert rows[-1].status == "ignored"  # the floor
    assert rows[0].points == int((imap.point_instance == 0).sum())
    table = rows_markdown(rows, limit=3)
    assert table.count("\n| ") == 3 and f"({len(rows) - 3} more)" in table


def test_false_positive_and_merge_status(scene):
    imap = _map_of(scene, drop=-1)
    pi = imap.point_instance.clone()
    pi[pi == 1] = 0  # instances 0 and 1 as one: a merge
    imap = InstanceMap(scene.name, imap.points, imap.colors, pi, imap.scores)
    view = ViewData.of(imap, scene.gt.instance_ids)
    row = instance_rows(view)[0]
    assert "merged" in row.status
    colors, _ = point_colors(view, "errors")
    if row.status.startswith("false positive"):
        assert (colors[(pi == 0).numpy()] == FALSE_POSITIVE_COLOR).all()


def test_best_view_crop(scene):
    imap = _map_of(scene)
    view = ViewData.of(imap, frames=scene.frames)
    shown = best_view_crop(view, 0)
    assert shown is not None
    framed, crop = shown
    frame = scene.frames[int(imap.best_view[0])]
    assert framed.shape == tuple(frame.rgb.shape)
    assert 0 < crop.shape[0] <= framed.shape[0] and crop.shape[2] == 3
    assert (framed == (230, 30, 30)).all(-1).sum() > 20  # the crop's box drawn on the frame
    # the crop spans the instance: at least the box of its GT pixels in that frame
    g = int(scene.gt.instance_ids[imap.point_instance == 0][0])
    vs, us = (frame.instance_ids == g).nonzero(as_tuple=True)
    assert frame.image_size == tuple(frame.rgb.shape[:2])  # one grid: boxes comparable
    assert crop.shape[0] >= 0.9 * int(vs.max() - vs.min()) and crop.shape[1] >= 0.9 * int(
        us.max() - us.min()
    )
    assert best_view_crop(ViewData.of(imap), 0) is None  # frames not loaded
    assert best_view_crop(view, imap.num_instances + 3) is None


def test_pick_instance_nearest_along_the_ray(scene):
    imap = _map_of(scene)
    view = ViewData.of(imap)
    k = 2
    target = imap.points[imap.point_instance == k].mean(0)
    sel = imap.points[imap.point_instance == k]
    target = sel[torch.argmin((sel - target).norm(dim=1))].numpy()
    origin = target + np.array([0.0, 0.0, 3.0])  # straight above it
    got = pick_instance(view, origin, target - origin, radius=0.02)
    assert got >= 0
    above = imap.points[imap.point_instance == got][:, 2].max()
    assert above >= target[2] - 1e-6  # the first surface the ray meets, not one below it
    assert pick_instance(view, origin, -(target - origin)) == -1  # pointing away
    assert pick_instance(view, origin, (0, 0, 0)) == -1


def test_frustum_pose(scene):
    frame = scene.frames[3]
    fov, aspect, wxyz, position = frustum_pose(frame)
    h, w = frame.image_size
    assert aspect == pytest.approx(w / h)
    assert fov == pytest.approx(2 * np.arctan(h / (2 * float(frame.K[1, 1]))))
    R = quaternion_to_rotation_matrix(torch.from_numpy(wxyz)[None])[0]
    assert torch.allclose(R, frame.cam_to_world[:3, :3].double(), atol=1e-5)
    assert np.allclose(position, frame.cam_to_world[:3, 3].numpy(), atol=1e-6)


def test_hits_markdown():
    from ovmap.query import QueryHit

    z = torch.zeros(3)
    hit = QueryHit(4, 0.31, torch.arange(10), z, z, z, "a bed")
    md = hits_markdown("a bed", [hit])
    assert "| 1 | 4 | 0.310 | 10 |" in md


def _config(preset="tiny"):
    return {
        "dataset": {"_target_": "ovmap.synthetic.dataset.SyntheticDataset", "preset": preset},
        "eval": {"benchmark": "class_agnostic", "base": "scannet200"},
    }


def test_source_run_folder_map_file_and_live(tmp_path, scene):
    imap = _map_of(scene)
    imap.config = _config()
    run = tmp_path / "run"
    imap.save(run / "maps" / f"{scene.name}.npz")
    src = ViewSource(run)
    assert not src.follow and [f.name for f in src.files] == [f"{scene.name}.npz"]
    view = src.load(src.files[0])
    assert view.comparison is not None and view.frames is not None
    assert torch.equal(view.gt, scene.gt.instance_ids)
    assert "no CLIP features" in view.note
    one = ViewSource(run / "maps" / f"{scene.name}.npz")
    assert one.files == src.files and not one.follow

    live = tmp_path / "liverun"
    (live / "live").mkdir(parents=True)
    (live / ".hydra").mkdir()
    (live / ".hydra" / "config.yaml").write_text(json.dumps(_config()))  # JSON is YAML
    follow = ViewSource(live)
    assert follow.follow and follow.files == [live / "live" / LATEST]
    assert follow.stamp(follow.files[0]) is None  # not written yet
    snap = InstanceMap(scene.name, imap.points, imap.colors, imap.point_instance, imap.scores)
    snap.save(live / "live" / LATEST)  # a snapshot: no config of its own
    assert follow.stamp(follow.files[0]) is not None
    assert follow.load(follow.files[0]).comparison is not None  # the run's config found
    assert ViewSource(live / "live").files == follow.files


def test_source_errors(tmp_path, scene):
    with pytest.raises(InputError, match="no run folder or map file"):
        ViewSource(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no instance map here"):
        ViewSource(tmp_path / "empty")
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(InputError, match=r"\.npz"):
        ViewSource(tmp_path / "x.png")
    imap = _map_of(scene)
    imap.config = {
        "dataset": {"_target_": "ovmap.synthetic.dataset.SyntheticDataset", "preset": "nope"}
    }
    path = imap.save(tmp_path / "m.npz")
    view = ViewSource(path).load(path)
    assert view.comparison is None and "cannot load scene" in view.note
    imap.config = {}
    imap.save(path)
    assert "names no dataset" in ViewSource(path).load(path).note


def test_gt_on_a_grown_cloud(scene):
    sub = torch.arange(0, scene.points.shape[0], 7)
    grown = scene.points[sub].clone()  # not the same cloud: fewer points
    imap = InstanceMap(
        scene.name, grown, scene.colors[sub], torch.full((sub.numel(),), -1), torch.ones(0)
    )
    _, inverse, counts = torch.unique(scene.points, dim=0, return_inverse=True, return_counts=True)
    single = counts[inverse[sub]] == 1  # vertices two touching parts share may go either way
    assert single.float().mean() > 0.98
    got = gt_on(imap.points, scene)
    assert torch.equal(got[single], scene.gt.instance_ids[sub][single])


def test_a_map_without_instances(scene):
    """``ovmap`` writes a 0-instance map when every instance is filtered out: every function
    of the page takes it (nothing indexes an instance that is not there)."""
    n = scene.points.shape[0]
    imap = InstanceMap(scene.name, scene.points, scene.colors, torch.full((n,), -1), torch.ones(0))
    view = ViewData.of(imap, scene.gt.instance_ids, labels=torch.zeros(0, dtype=torch.int64),
                       frames=scene.frames)  # fmt: skip
    assert int(view.comparison.missed.sum()) == view.comparison.gt_ids.numel()  # all missed
    for mode in COLOR_MODES:
        colors, _ = point_colors(view, mode)
        assert colors.shape == (n, 3)
    assert visible_points(view, 0.5).all()  # no instance to filter out
    assert instance_rows(view) == [] and rows_markdown([]) == NO_INSTANCES
    assert best_view_crop(view, 0) is None
    above = scene.points[0].numpy() + np.array([0.0, 0.0, 1.0])
    assert pick_instance(view, above, (0, 0, -1)) == -1  # a point under the ray: no instance
