"""The embedded synthetic benchmark: layout, mesh, trajectory, rendering, sensor artefacts, API."""

import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from eval.classes import scannet200_classes
from ovmap.data.base import Dataset
from ovmap.errors import InputError
from ovmap.synthetic import (
    PRESETS,
    SensorArtefacts,
    SyntheticDataset,
    SyntheticFrameSource,
    apply_sensor_artefacts,
    make_synthetic_layout,
    make_synthetic_scene,
    resolve_preset,
    scannet_intrinsics,
)
from ovmap.synthetic.artefacts import edge_mask
from ovmap.synthetic.mesh import SyntheticMesh
from ovmap.synthetic.trajectory import look_pose

WALL_ID, FLOOR_ID = 1, 3


@pytest.fixture(scope="module")
def scene():
    return make_synthetic_scene("tiny", seed=0)


@pytest.fixture(scope="module")
def clean_frames(scene):
    return [scene.frames.render(i, artefacts=False) for i in range(len(scene.frames))]


@pytest.fixture(scope="module")
def layers(scene):
    return [scene.frames.render_layers(i) for i in range(len(scene.frames))]


def _unproject(frame):
    """(P, 3) world points of the valid pixels of a frame, and the (P,) pixel mask."""
    h, w = frame.depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    K = frame.K.to(torch.float64)
    z = frame.depth.to(torch.float64)
    cam = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    pose = frame.cam_to_world.to(torch.float64)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    valid = frame.depth > 0
    return world[valid].numpy(), valid


# ---------------------------------------------------------------- scene and mesh


def test_same_seed_same_scene_other_seed_other_layout(scene):
    again = make_synthetic_scene("tiny", seed=0)
    assert torch.equal(scene.points, again.points)
    assert torch.equal(scene.faces, again.faces)
    assert torch.equal(scene.colors, again.colors)
    assert torch.equal(scene.gt.instance_ids, again.gt.instance_ids)
    a, b = scene.frames[0], again.frames[0]
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth)
    assert torch.equal(a.instance_ids, b.instance_ids)
    other = make_synthetic_scene("tiny", seed=1)
    assert other.meta["room_size"] != scene.meta["room_size"]
    assert other.points.shape != scene.points.shape or not torch.equal(other.points, scene.points)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_instance_counts_and_no_interpenetration(preset):
    lo, hi = PRESETS[preset].instances
    assert 15 <= lo <= hi <= 40
    for seed in range(4):
        layout = make_synthetic_layout(preset, seed)
        assert lo <= len(layout.objects) <= hi
        assert [o.instance for o in layout.objects] == list(range(1, len(layout.objects) + 1))
        boxes = [(o.instance, b) for o in layout.objects for b in o.part_aabbs()]
        owner = np.array([k for k, _ in boxes])
        lo_, hi_ = np.array([b[0] for _, b in boxes]), np.array([b[1] for _, b in boxes])
        # (P, P, 3) overlap of every pair of part boxes
        inter = np.minimum(hi_[:, None], hi_[None]) - np.maximum(lo_[:, None], lo_[None])
        overlap = (inter > 1e-3).all(-1) & (owner[:, None] != owner[None])
        assert not overlap.any(), f"{preset} seed {seed}: parts of different objects interpenetrate"
        size = layout.size
        assert (lo_[:, :2] > -1e-6).all() and (hi_[:, :2] < size[:2] + 1e-6).all()
        assert (lo_[:, 2] > -1e-6).all() and (hi_[:, 2] < size[2]).all()


def test_presets_have_the_advertised_scale():
    tiny, default, scannet = PRESETS["tiny"], PRESETS["default"], PRESETS["scannet"]
    assert tiny.image_size == (240, 320) and tiny.frames == 20
    assert default.frames == 60 and scannet.frames == 300 and scannet.image_size == (480, 640)


def test_mesh_spacing_is_2_to_3_cm(scene):
    edges = torch.cat([scene.faces[:, [0, 1]], scene.faces[:, [1, 2]], scene.faces[:, [2, 0]]])
    edges = torch.unique(torch.sort(edges, dim=1).values, dim=0)
    length = (scene.points[edges[:, 0]] - scene.points[edges[:, 1]]).norm(dim=1)
    assert 0.02 <= float(length.median()) <= 0.03


def test_z_up_metres_floor_at_zero(scene):
    assert scene.points.dtype == torch.float32 and scene.faces.dtype == torch.int64
    assert scene.colors.dtype == torch.uint8
    labels = scene.gt.label_ids
    floor = scene.points[labels == FLOOR_ID]
    assert float(floor[:, 2].abs().max()) < 1e-6
    assert float(scene.points[:, 2].min()) > -1e-6
    w, d, h = scene.meta["room_size"]
    assert float(scene.points[:, 2].max()) <= h + 1e-5
    assert 3 <= w <= 8 and 3 <= d <= 8
    walls = scene.points[labels == WALL_ID]
    assert float(walls[:, 2].max()) == pytest.approx(h, abs=1e-5)


def test_gt_ids_are_scannet200_label_times_1000_plus_instance(scene):
    valid = {c.id for c in scannet200_classes()}
    ids = scene.gt.instance_ids
    assert (ids > 0).all()
    labels, inst = torch.unique(ids // 1000), torch.unique(ids % 1000)
    assert set(labels.tolist()) <= valid
    pairs = torch.unique(ids)
    assert len(torch.unique(pairs % 1000)) == len(pairs), "an instance number has two labels"
    objects = scene.meta["objects"]
    assert sorted(objects) == inst.tolist() == list(range(1, len(inst) + 1))
    n_objects = sum(not o["structure"] for o in objects.values())
    assert 15 <= n_objects <= 40
    assert {o["class"] for o in objects.values() if o["structure"]} == {"wall", "floor"}
    for k, o in objects.items():
        assert o["gt_id"] == o["label_id"] * 1000 + k
        assert int((ids == o["gt_id"]).sum()) == o["num_vertices"] > 0


def test_reflective_objects_are_present(scene):
    objects = scene.meta["objects"].values()
    reflective = {o["class"] for o in objects if o["reflective"]}
    assert {"window", "mirror", "tv", "monitor"} <= reflective


def test_touching_and_stacked_pairs_exist(scene):
    objects = scene.meta["objects"]
    stacked = []
    for a, oa in objects.items():
        for b, ob in objects.items():
            if a == b or oa["structure"] or ob["structure"]:
                continue
            (alo, ahi), (blo, bhi) = np.array(oa["bbox"]), np.array(ob["bbox"])
            xy_overlap = (np.minimum(ahi[:2], bhi[:2]) > np.maximum(alo[:2], blo[:2])).all()
            if xy_overlap and abs(alo[2] - bhi[2]) < 1e-3:
                stacked.append((oa["class"], ob["class"]))
    assert ("monitor", "desk") in stacked or ("keyboard", "desk") in stacked
    kinds = {kind for _, _, kind in scene.meta["contacts"]}
    assert kinds == {"on", "against"}
    for a, b, kind in scene.meta["contacts"]:
        if kind == "on":
            assert objects[a]["support"] == b


@pytest.mark.parametrize("preset", ["default", "scannet"])
def test_bigger_layouts_have_stacks_and_touches(preset):
    for seed in range(3):
        layout = make_synthetic_layout(preset, seed)
        kinds = [kind for _, _, kind in layout.contacts]
        assert kinds.count("on") >= 3 and kinds.count("against") >= 1
        names = {o.spec.name for o in layout.objects}
        assert {"desk", "monitor", "tv", "window", "mirror", "door"} <= names


# ---------------------------------------------------------------- cameras


def test_trajectory_is_handheld_like(scene):
    poses = scene.frames.poses().to(torch.float64)
    R = poses[:, :3, :3]
    assert torch.allclose(
        R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-5
    )
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=torch.float64), atol=1e-5)
    z = poses[:, 2, 3]
    assert (z >= 1.2 - 1e-6).all() and (z <= 1.7 + 1e-6).all()
    pitch = torch.rad2deg(torch.asin(-poses[:, 2, 2]))  # optical axis below the horizon
    assert (pitch >= 15 - 1e-3).all() and (pitch <= 35 + 1e-3).all()
    step = (poses[1:, :3, 3] - poses[:-1, :3, 3]).norm(dim=1)
    assert float(step.max()) < 0.8
    w, d, _ = scene.meta["room_size"]
    assert (poses[:, 0, 3] > 0.5).all() and (poses[:, 0, 3] < w - 0.5).all()
    assert (poses[:, 1, 3] > 0.5).all() and (poses[:, 1, 3] < d - 0.5).all()


def test_every_frame_sees_plenty_of_valid_depth(clean_frames):
    for f in clean_frames:
        valid = f.depth > 0
        assert float(valid.float().mean()) > 0.7
        assert float(f.depth[valid].median()) > 0.6


def test_intrinsics_are_scannet_like_scaled():
    K = scannet_intrinsics(480, 640)
    expected = torch.tensor([[577.87, 0, 319.5], [0, 577.87, 239.5], [0, 0, 1]])
    assert torch.allclose(K, expected)
    K = scannet_intrinsics(120, 160)
    expected = torch.tensor([[577.87 / 4, 0, 79.5], [0, 577.87 / 4, 59.5], [0, 0, 1]])
    assert torch.allclose(K, expected)


def test_frame_fields(scene):
    f = scene.frames[3]
    assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == torch.uint8
    assert f.depth.shape == (240, 320) and f.depth.dtype == torch.float32
    assert f.instance_ids.dtype == torch.int64 and f.rgb_K is None
    assert f.name == "000003" and f.index == 3
    assert torch.equal(f.K, scannet_intrinsics(240, 320))
    assert torch.equal(f.cam_to_world, scene.frames.poses()[3])
    assert torch.equal(scene.frames.intrinsics(), f.K.expand(len(scene.frames), 3, 3))


# ---------------------------------------------------------------- rendering


def _plane_source(corners, pose, K, size):
    vertices = torch.tensor(np.asarray(corners), dtype=torch.float32)
    mesh = SyntheticMesh(
        vertices=vertices,
        faces=torch.tensor([[0, 1, 2], [0, 2, 3]]),
        colors=torch.full((4, 3), 128, dtype=torch.uint8),
        vertex_ids=torch.full((4,), 2001, dtype=torch.int64),
        face_ids=torch.full((2,), 2001, dtype=torch.int64),
        face_reflective=torch.zeros(2, dtype=torch.bool),
        instances=torch.tensor([1]),
    )
    return SyntheticFrameSource(mesh, pose[None].float(), K, size, SensorArtefacts.none(), 0)


def test_depth_of_a_plane_facing_the_camera_is_exact():
    pose = torch.from_numpy(
        look_pose(np.array([[0.3, -0.2, 1.4]]), np.array([0.7]), np.array([0.5]), np.array([0.1]))
    )[0]
    right, down, forward = pose[:3, 0].numpy(), pose[:3, 1].numpy(), pose[:3, 2].numpy()
    centre = pose[:3, 3].numpy() + 2.5 * forward  # a plane 2.5 m ahead, perpendicular to the axis
    corners = [
        centre + 50 * (sx * right + sy * down) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    K = scannet_intrinsics(48, 64)
    frame = _plane_source(corners, pose, K, (48, 64)).render(0, artefacts=False)
    assert torch.allclose(frame.depth, torch.full((48, 64), 2.5), atol=1e-4)
    assert (frame.instance_ids == 2001).all()


def test_depth_of_the_floor_seen_obliquely_is_exact():
    h, w = 30, 40
    K = scannet_intrinsics(h, w)
    pose = torch.from_numpy(
        look_pose(
            np.array([[0.0, 0.0, 1.5]]),
            np.array([0.3]),
            np.array([math.radians(40)]),
            np.array([0.05]),
        )
    )[0]
    corners = [(-50, -50, 0), (50, -50, 0), (50, 50, 0), (-50, 50, 0)]
    frame = _plane_source(corners, pose, K, (h, w)).render(0, artefacts=False)
    expected = torch.zeros(h, w, dtype=torch.float64)
    Kd = K.double()
    for v in range(h):  # naive per-pixel: the ray K^-1 [u, v, 1] meets z = 0 at t, z-depth = t
        for u in range(w):
            ray = pose[:3, :3] @ torch.tensor(
                [(u - Kd[0, 2]) / Kd[0, 0], (v - Kd[1, 2]) / Kd[1, 1], 1.0], dtype=torch.float64
            )
            if ray[2] < 0:
                expected[v, u] = -pose[2, 3] / ray[2]
    assert torch.allclose(frame.depth.double(), expected, rtol=1e-4, atol=1e-4)


def test_unprojected_clean_depth_lands_on_the_mesh(scene, clean_frames):
    tree = cKDTree(scene.points.numpy())
    spacing = scene.meta["params"]["spacing"]
    gt = scene.gt.instance_ids.numpy()
    agree = total = 0
    for f in clean_frames[::3]:
        world, valid = _unproject(f)
        dist, nearest = tree.query(world)
        assert dist.max() < spacing
        agree += int((gt[nearest] == f.instance_ids[valid].numpy()).sum())
        total += len(world)
    assert agree / total > 0.95


def test_instance_image_shows_reflective_objects_without_depth_under_artefacts(scene, layers):
    reflective_ids = {o["gt_id"] for o in scene.meta["objects"].values() if o["reflective"]}
    share = sum(float(lay.reflective.float().mean()) for lay in layers) / len(layers)
    assert share > 0.01, "reflective surfaces must be big and frequent enough to matter"
    for i, lay in enumerate(layers):
        if lay.reflective.any():
            shown = set(torch.unique(lay.instance_ids[lay.reflective]).tolist())
            assert shown <= reflective_ids
            frame = scene.frames.render(i)
            assert (frame.depth[lay.reflective] == 0).all()
            break


def test_frames_are_lazy_and_poses_need_no_rendering(monkeypatch):
    scene = make_synthetic_scene("tiny", seed=2)

    def fail(self, i):
        raise AssertionError("rendered")

    monkeypatch.setattr(SyntheticFrameSource, "render_layers", fail)
    assert len(scene.frames) == PRESETS["tiny"].frames
    assert scene.frames.poses().shape == (len(scene.frames), 4, 4)
    assert scene.frames.intrinsics().shape == (len(scene.frames), 3, 3)
    assert scene.frames._raycaster is None
    with pytest.raises(AssertionError, match="rendered"):
        scene.frames[0]


def test_pickle_round_trip(scene):
    before = scene.frames[1]
    assert scene.frames._raycaster is not None
    copy = pickle.loads(pickle.dumps(scene))
    assert copy.frames._raycaster is None
    assert torch.equal(copy.points, scene.points) and copy.meta == scene.meta
    after = copy.frames[1]
    assert torch.equal(before.depth, after.depth) and torch.equal(before.rgb, after.rgb)


# ---------------------------------------------------------------- sensor artefacts


def _only(**kw):
    return dataclasses.replace(SensorArtefacts.none(), **kw)


def _with(scene, artefacts):
    source = pickle.loads(pickle.dumps(scene.frames))
    source.artefacts = artefacts
    return source


def test_all_artefacts_off_gives_clean_depth(scene, clean_frames):
    source = _with(scene, SensorArtefacts.none())
    for i in (0, 5):
        assert torch.equal(source[i].depth, clean_frames[i].depth)


def test_default_artefacts_are_seeded_per_frame(scene):
    a, b = scene.frames[4], scene.frames[4]
    assert torch.equal(a.depth, b.depth)
    clean = scene.frames.render(4, artefacts=False)
    assert not torch.equal(a.depth, clean.depth)
    assert torch.equal(a.rgb, clean.rgb)


def test_reflective_holes_only_on_reflective_surfaces(scene, clean_frames, layers):
    source = _with(scene, _only(reflective_holes=True))
    holes_seen = 0
    for i, lay in enumerate(layers):
        depth = source[i].depth
        holes = (depth == 0) & (clean_frames[i].depth > 0)
        assert torch.equal(holes, lay.reflective & (lay.depth > 0))
        assert torch.equal(depth[~holes], clean_frames[i].depth[~holes])
        holes_seen += int(holes.sum())
    assert holes_seen > 0


def test_noise_grows_with_distance():
    ramp = torch.linspace(0.5, 3.5, 200).repeat(300, 1)  # (300, 200), metres
    flat = torch.zeros(300, 200)
    out = apply_sensor_artefacts(
        ramp, flat.bool(), flat + 1, flat.long(), _only(depth_noise=True), seed=0, frame=0
    )
    err = out - ramp
    near, far = err[:, :20].std(), err[:, -20:].std()
    sigma = SensorArtefacts().noise_sigma_1m
    assert float(near) == pytest.approx(sigma * 0.65**2, rel=0.2)
    assert float(far) == pytest.approx(sigma * 3.35**2, rel=0.2)
    assert (out > 0).all()


def test_max_range_removes_far_depth(scene, clean_frames):
    source = _with(scene, _only(max_range=True, max_depth=2.0))
    for i in (0, 4, 8):
        depth, clean = source[i].depth, clean_frames[i].depth
        assert float(depth.max()) <= 2.0
        near = clean <= 2.0
        assert torch.equal(depth[near], clean[near]) and (depth[~near] == 0).all()


def test_grazing_dropout_hits_only_grazing_pixels(scene, clean_frames, layers):
    source = _with(scene, _only(grazing_dropout=True, grazing_prob=1.0, grazing_cos=0.3))
    dropped_any = False
    for i in (0, 3, 6, 9):
        dropped = (source[i].depth == 0) & (clean_frames[i].depth > 0)
        grazing = (layers[i].cos_incidence < 0.3) & (layers[i].depth > 0)
        assert torch.equal(dropped, grazing)
        dropped_any |= bool(dropped.any())
    assert dropped_any


def test_boundary_dropout_stays_in_a_band_around_edges(scene, clean_frames, layers):
    width = 2
    source = _with(scene, _only(boundary_dropout=True, boundary_prob=1.0, boundary_width=width))
    for i in (1, 7):
        lay = layers[i]
        edges = edge_mask(lay.depth, lay.instance_ids, SensorArtefacts().boundary_jump)
        grown = F.max_pool2d(edges[None, None].float(), 2 * width - 1, 1, width - 1)
        band = grown[0, 0] > 0
        dropped = (source[i].depth == 0) & (clean_frames[i].depth > 0)
        assert edges.any() and (dropped[edges]).all()  # the edge ring drops with probability 1
        assert not (dropped & ~band).any()


def test_edge_mask_marks_both_sides_of_instance_and_depth_steps():
    depth = torch.ones(4, 6)
    depth[:, 4:] = 3.0
    ids = torch.zeros(4, 6, dtype=torch.int64)
    ids[2:, :] = 7
    edges = edge_mask(depth, ids, 0.05)
    expected = torch.zeros(4, 6, dtype=torch.bool)
    expected[:, 3:5] = True
    expected[1:3, :] = True
    assert torch.equal(edges, expected)


def test_artefact_config_is_checked():
    assert not SensorArtefacts.none().any_enabled
    assert SensorArtefacts.from_dict({"depth_noise": False}).depth_noise is False
    with pytest.raises(InputError, match="unknown sensor artefact"):
        SensorArtefacts.from_dict({"noise": 1.0})
    with pytest.raises(InputError, match=r"in \[0, 1\]"):
        SensorArtefacts(grazing_prob=2.0)


# ---------------------------------------------------------------- API


def test_bad_preset_names_the_valid_ones():
    with pytest.raises(InputError, match="default, scannet, tiny"):
        make_synthetic_scene("huge")
    with pytest.raises(InputError, match="unknown synthetic preset parameter"):
        resolve_preset("tiny", {"rooms": 3})
    with pytest.raises(InputError, match="seed"):
        make_synthetic_scene("tiny", seed=-1)


def test_overrides_change_the_preset():
    scene = make_synthetic_scene("tiny", seed=0, frames=3, image_size=(24, 32))
    assert len(scene.frames) == 3 and scene.frames[2].depth.shape == (24, 32)
    assert scene.meta["params"]["frames"] == 3


def test_dataset_yields_named_scenes_from_plain_values():
    ds = SyntheticDataset(
        "tiny",
        seeds=[0, 3],
        artefacts={"depth_noise": False},
        preset_overrides={"frames": 2, "image_size": [24, 32]},
    )
    assert isinstance(ds, Dataset) and len(ds) == 2
    assert ds.scene_names() == ["synthetic_tiny_s0", "synthetic_tiny_s3"]
    scene = ds.load_scene("synthetic_tiny_s3")
    assert scene.meta["seed"] == 3 and len(scene.frames) == 2
    assert scene.frames.artefacts.depth_noise is False
    with pytest.raises(InputError, match="synthetic_tiny_s0, synthetic_tiny_s3"):
        ds.load_scene("synthetic_tiny_s1")
