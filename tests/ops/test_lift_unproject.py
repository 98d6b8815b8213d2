"""The unprojection lift and the released per-frame cleanup against naive loops.

Every oracle here is a loop written from our reading of the paper (Sec. III-A) and of the
released OV-MAP code: agreement shows that the vectorised ops do what we read, not that they
equal the released code. Only ``dbscan_clusters`` is also checked against the released code's
own tool, scikit-learn's ``DBSCAN`` (skipped where scikit-learn is not installed).
"""

import math

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.camera import look_at, points_near_frustum, project_to_cameras
from ovmap.ops.lift import (
    FrameCloud,
    MaskFilter,
    attach_to_scene,
    filter_frame_masks,
    lift_masks_by_projection,
    lift_masks_by_unprojection,
    smooth_frame_labels,
    unproject_labels,
    voxelize_frame_cloud,
)
from ovmap.ops.postprocess import dbscan_clusters
from ovmap.ops.render import render_point_depth

K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]])
SIZE = (18, 24)


def _poses():
    return torch.stack(
        [
            look_at(torch.tensor([1.0, -2.0, 1.5]), torch.tensor([1.0, 1, 0.5])),
            look_at(torch.tensor([3.0, 1.0, 1.2]), torch.tensor([1.0, 1, 0.5])),
        ]
    )


def _scene(seed=0, n=400):
    """Random points in a 2 × 2 × 1 m box seen by two cameras, their rendered depth (with
    noise) and random label images."""
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 2.0, 1.0])
    poses = _poses()
    depth = render_point_depth(points, K, poses, SIZE).depth
    depth = torch.where(depth > 0, depth + 0.01 * torch.randn(depth.shape, generator=g), depth)
    labels = torch.randint(0, 4, (2, *SIZE), generator=g, dtype=torch.int32)
    return points, labels, depth, poses


def _naive_pixel_points(labels, depth, K, poses):
    """[(frame, pixel, (x, y, z) world, camera depth, label)] by a loop over pixels."""
    out = []
    b, h, w = depth.shape
    Kinv = torch.linalg.inv(K.double())
    for f in range(b):
        T = poses[f].double()
        for v in range(h):
            for u in range(w):
                d = float(depth[f, v, u])
                if d <= 0:
                    continue
                cam = Kinv @ torch.tensor([u * d, v * d, d], dtype=torch.float64)
                world = T[:3, :3] @ cam + T[:3, 3]
                out.append((f, v * w + u, tuple(world.tolist()), d, int(labels[f, v, u])))
    return out


def _naive_unproject_lift(points, labels, depth, K, poses, radius, drop_unlabelled=False):
    """{(frame, label, point)}: every scene point joins the mask of its nearest valid pixel."""
    pix = _naive_pixel_points(labels, depth, K, poses)
    if drop_unlabelled:
        pix = [p for p in pix if p[4] > 0]
    pts = points.double().tolist()
    pairs = set()
    for f in range(depth.shape[0]):
        frame_pix = [p for p in pix if p[0] == f]
        for n, q in enumerate(pts):
            best, lab = math.inf, 0
            for p in frame_pix:
                dist = math.dist(q, p[2])
                if dist < best:
                    best, lab = dist, p[4]
            if best <= radius and lab > 0:
                pairs.add((f, lab, n))
    return pairs


def _pairs(out):
    return {
        (int(out.mask_frame[m]), int(out.mask_label[m]), int(p))
        for p, m in zip(out.point_idx, out.mask_idx)
    }


# --------------------------------------------------------------------------- DBSCAN


def naive_dbscan(xyz, eps, min_samples):
    """DBSCAN of one cloud (M, 3) as scikit-learn's ``dbscan_inner`` runs it, read literally:
    seeds in index order, depth-first growth, border points labelled by the first cluster that
    reaches them. Shows consistency with our reading of scikit-learn, not fidelity."""
    n = len(xyz)
    nbrs = [[j for j in range(n) if math.dist(xyz[i], xyz[j]) <= eps] for i in range(n)]
    core = [len(nb) >= min_samples for nb in nbrs]
    labels = [-1] * n
    cluster = 0
    for i in range(n):
        if labels[i] != -1 or not core[i]:
            continue
        stack = [i]
        while stack:
            x = stack.pop()
            if labels[x] != -1:
                continue
            labels[x] = cluster
            if core[x]:
                stack += [y for y in nbrs[x] if labels[y] == -1]
        cluster += 1
    return np.array(labels)


def _blobs(seed, n=200):
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(6, 3, generator=g)
    which = torch.randint(0, 6, (n,), generator=g)
    points = centres[which] + 0.03 * torch.randn(n, 3, generator=g)
    inst = torch.randint(-1, 3, (n,), generator=g)
    return points, inst


def _per_instance(points, inst, run):
    """Labels of ``run(xyz)`` on each instance, numbered globally in (instance, label) order."""
    out = np.full(len(inst), -1)
    offset = 0
    for v in sorted(set(inst.tolist()) - {-1}):
        idx = (inst == v).nonzero().squeeze(1).numpy()
        lab = np.asarray(run(points[idx].double().numpy()))
        out[idx] = np.where(lab >= 0, lab + offset, -1)
        offset += int(lab.max()) + 1 if (lab >= 0).any() else 0
    return out.tolist()


@pytest.mark.parametrize(("seed", "min_samples"), [(0, 5), (1, 3), (2, 8), (3, 1)])
def test_dbscan_clusters_matches_naive_sklearn_loop(seed, min_samples):
    points, inst = _blobs(seed)
    got = dbscan_clusters(points, inst, 0.08, min_samples).tolist()
    expected = _per_instance(points, inst, lambda x: naive_dbscan(x, 0.08, min_samples))
    assert got == expected
    assert len(set(got)) > 3


@pytest.mark.parametrize("seed", range(4))
def test_dbscan_clusters_equals_scikit_learn(seed):
    """Fidelity: the released code clusters with ``sklearn.cluster.DBSCAN``."""
    cluster = pytest.importorskip("sklearn.cluster")
    points, inst = _blobs(seed, n=400)
    got = dbscan_clusters(points, inst, 0.05, 5).tolist()
    expected = _per_instance(
        points, inst, lambda x: cluster.DBSCAN(eps=0.05, min_samples=5).fit(x).labels_
    )
    assert got == expected


def test_dbscan_border_point_goes_to_the_first_cluster_not_the_nearest():
    # Two 4-core clusters A (points 0-3) and C (5-8); the border point B = (0.15, 0) is within
    # eps of one core of each, nearer C's (5 cm) than A's (9 cm): scikit-learn gives it to A,
    # the first cluster to reach it (split_disconnected would give it to C).
    a = [[0.0, 0], [0.06, 0], [0.03, 0.03], [0.03, -0.03]]
    c = [[0.20, 0], [0.27, 0], [0.27, 0.03], [0.24, -0.05]]
    pts = torch.tensor([[x, y, 0.0] for x, y in [*a, [0.15, 0.0], *c]])
    inst = torch.zeros(9, dtype=torch.long)
    got = dbscan_clusters(pts, inst, eps=0.095, min_samples=4).tolist()
    assert got == [0, 0, 0, 0, 0, 1, 1, 1, 1]
    assert got == naive_dbscan(pts.double().numpy(), 0.095, 4).tolist()


# --------------------------------------------------------------------------- unprojection


def test_unproject_labels_matches_naive_loop():
    _, labels, depth, poses = _scene()
    cloud = unproject_labels(labels, depth, K, poses)
    naive = _naive_pixel_points(labels, depth, K, poses)
    assert cloud.num_points == len(naive) > 50
    assert cloud.frame.tolist() == [p[0] for p in naive]
    assert cloud.pixel.tolist() == [p[1] for p in naive]
    assert cloud.label.tolist() == [p[4] for p in naive]
    torch.testing.assert_close(cloud.depth, torch.tensor([p[3] for p in naive]))
    torch.testing.assert_close(
        cloud.xyz.double(),
        torch.tensor([p[2] for p in naive], dtype=torch.float64),
        atol=1e-5,
        rtol=0,
    )


@pytest.mark.parametrize("drop_unlabelled", [False, True])
def test_unproject_lift_matches_naive_loop(drop_unlabelled):
    points, labels, depth, poses = _scene()
    out = lift_masks_by_unprojection(
        points, labels, depth, K, poses, radius=0.05, drop_unlabelled=drop_unlabelled
    )
    expected = _naive_unproject_lift(points, labels, depth, K, poses, 0.05, drop_unlabelled)
    assert _pairs(out) == expected
    assert len(expected) > 30
    for m in range(out.num_masks):
        f, lab = int(out.mask_frame[m]), int(out.mask_label[m])
        assert int(out.pixel_count[m]) == int((labels[f] == lab).sum())
        assert int(out.point_count[m]) == int((out.mask_idx == m).sum())


def test_unlabelled_pixels_block_unless_dropped():
    # One camera looking down +z at a plane 1 m away; pixel (0, 0) has mask 1, pixel (1, 0) none.
    Kc = torch.tensor([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 1]])
    labels = torch.tensor([[[1, 0]]], dtype=torch.int32)
    depth = torch.ones(1, 1, 2)
    pts = torch.tensor([[0.08, 0.0, 1.0]])  # 8 cm from pixel 0's point, 2 cm from pixel 1's
    plain = lift_masks_by_unprojection(pts, labels, depth, Kc, torch.eye(4)[None], radius=0.1)
    assert plain.num_masks == 0  # the nearest pixel point has no mask
    dropped = lift_masks_by_unprojection(
        pts, labels, depth, Kc, torch.eye(4)[None], radius=0.1, drop_unlabelled=True
    )
    assert _pairs(dropped) == {(0, 1, 0)}


def test_plane_round_trip_attaches_exactly_the_expected_points():
    """Unproject a known plane, offset points along its normal: only those within 3 cm attach,
    each to the mask of its own pixel."""
    h, w = 6, 8
    Kc = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]])
    pose = look_at(torch.tensor([0.5, -2.0, 1.0]), torch.tensor([0.5, 0.0, 1.0]))  # plane y = 0
    depth = torch.full((1, h, w), 2.0)
    labels = torch.zeros(1, h, w, dtype=torch.int32)
    labels[0, :, : w // 2] = 1
    labels[0, :, w // 2 :] = 2
    labels[0, 0, 0] = 0  # one pixel without a mask
    uu, vv = torch.meshgrid(torch.arange(w), torch.arange(h), indexing="xy")
    cam = torch.stack([(uu - 3.5) / 8.0 * 2.0, (vv - 2.5) / 8.0 * 2.0, torch.full_like(uu, 2.0)])
    world = (pose[:3, :3] @ cam.reshape(3, -1).double().float()).T + pose[:3, 3]  # (H·W, 3)
    normal = pose[:3, 2]  # the optical axis is the plane's normal here
    near = world + 0.02 * normal  # 2 cm behind the plane: attach
    far = world - 0.05 * normal  # 5 cm in front: do not
    outside = world[:4] + torch.tensor([0.0, 0.0, 5.0])  # well outside the frustum
    pts = torch.cat([world, near, far, outside])
    out = lift_masks_by_unprojection(pts, labels, depth, Kc, pose[None], radius=0.03)
    lab = labels[0].reshape(-1)
    expected = {(0, int(lab[i]), i) for i in range(h * w) if lab[i] > 0}
    expected |= {(0, int(lab[i]), h * w + i) for i in range(h * w) if lab[i] > 0}
    assert _pairs(out) == expected
    assert out.point_count.tolist() == [2 * (h * w // 2 - 1), 2 * (h * w // 2)]
    assert out.pixel_count.tolist() == [h * w // 2 - 1, h * w // 2]
    # the projection lift agrees on the points lying on the plane (and rejects the others)
    proj = lift_masks_by_projection(pts, labels, depth, Kc, pose[None], depth_tolerance=0.03)
    assert {p for p in _pairs(proj) if p[2] < h * w} == {p for p in expected if p[2] < h * w}


def test_points_near_frustum_is_conservative_and_matches_naive_planes():
    g = torch.Generator().manual_seed(3)
    points = torch.rand(500, 3, generator=g) * 4 - torch.tensor([1.0, 1.0, 1.0])
    poses = _poses()
    rng = torch.tensor([[0.5, 3.0], [1.0, 2.5]])
    margin = 0.1
    got = points_near_frustum(points, K, poses, SIZE, rng, margin)
    proj = project_to_cameras(points, K, poses)
    h, w = SIZE
    for b in range(2):
        w2c = torch.linalg.inv(poses[b].double())
        for n in range(points.shape[0]):
            p = w2c[:3, :3] @ points[n].double() + w2c[:3, 3]
            normals = [
                K[0].double(),
                (w - 1) * K[2].double() - K[0].double(),
                K[1].double(),
                (h - 1) * K[2].double() - K[1].double(),
            ]
            dists = [float(nv @ p / nv.norm()) for nv in normals]
            dists += [float(p[2]) - float(rng[b, 0]), float(rng[b, 1]) - float(p[2])]
            assert bool(got[b, n]) == all(d >= -margin - 1e-5 for d in dists) or any(
                abs(d + margin) < 1e-5 for d in dists
            )
            # every point inside the frustum passes
            u, v, z = float(proj.uv[b, n, 0]), float(proj.uv[b, n, 1]), float(proj.z[b, n])
            if 0 <= u <= w - 1 and 0 <= v <= h - 1 and rng[b, 0] <= z <= rng[b, 1]:
                assert bool(got[b, n])
    assert 0 < int(got.sum()) < got.numel()


def test_attach_to_scene_matches_brute_force_nearest():
    points, labels, depth, poses = _scene(seed=4)
    cloud = unproject_labels(labels, depth, K, poses)
    near = attach_to_scene(points, cloud, K, poses, SIZE, radius=0.04)
    d = torch.cdist(points.double(), cloud.xyz.double())  # (N, P)
    expected = set()
    for f in range(2):
        in_f = cloud.frame == f
        df = torch.where(in_f[None], d, math.inf)
        best, arg = df.min(dim=1)
        expected |= {(f, n, int(arg[n])) for n in range(points.shape[0]) if best[n] <= 0.04}
    got = set(zip(near.frame.tolist(), near.point.tolist(), near.source.tolist()))
    assert got == expected and len(got) > 30


# --------------------------------------------------------------------------- cleanup ops


def _random_cloud(seed, n=300, frames=2, labels=4, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g, dtype=torch.float64).float() * scale
    frame = torch.sort(torch.randint(0, frames, (n,), generator=g)).values
    label = torch.randint(0, labels, (n,), generator=g)
    return FrameCloud(xyz, frame, torch.arange(n), xyz[:, 2] + 1.0, label)


def _naive_voxelize(cloud, size):
    first = {}
    for i in range(cloud.num_points):
        cell = tuple(math.floor(float(c) / size) for c in cloud.xyz[i].double())
        first.setdefault((int(cloud.frame[i]), cell), i)
    return sorted(first.values())


def test_voxelize_matches_naive_loop():
    cloud = _random_cloud(5, n=400)
    out = voxelize_frame_cloud(cloud, 0.1)
    expected = _naive_voxelize(cloud, 0.1)
    assert out.pixel.tolist() == expected and len(expected) < cloud.num_points
    assert torch.equal(out.label, cloud.label[expected])
    # voxel indices too large for one int64 key take the slower unique over rows
    tiny = voxelize_frame_cloud(cloud, 1e-15)
    assert tiny.pixel.tolist() == _naive_voxelize(cloud, 1e-15) == list(range(cloud.num_points))


def _naive_smooth(cloud, k):
    """The released kNN smoothing as we read it, one point at a time."""
    out = []
    for i in range(cloud.num_points):
        same = [j for j in range(cloud.num_points) if cloud.frame[j] == cloud.frame[i] and j != i]
        same.sort(key=lambda j: float((cloud.xyz[j].double() - cloud.xyz[i].double()).norm()))
        votes = [int(cloud.label[j]) for j in same[:k] if cloud.label[j] > 0]
        if votes:
            count = np.bincount(votes)
            out.append(int(np.argmax(count)))  # first maximum: the lowest tied label
        else:
            out.append(int(cloud.label[i]))
    return out


@pytest.mark.parametrize(("seed", "k"), [(0, 20), (1, 5), (2, 1)])
def test_smooth_frame_labels_matches_naive_loop(seed, k):
    cloud = _random_cloud(seed, n=150, frames=3)
    assert smooth_frame_labels(cloud, k).tolist() == _naive_smooth(cloud, k)


def test_smooth_small_frames_use_all_their_points():
    # frame 1 has 3 points, fewer than k + 1: its points see only each other
    xyz = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.0, 0, 0.001], [0.0, 0, 0.002]])
    c = FrameCloud(
        xyz,
        torch.tensor([0, 0, 1, 1, 1]),
        torch.arange(5),
        torch.ones(5),
        torch.tensor([5, 5, 0, 2, 0]),
    )
    assert smooth_frame_labels(c, k=20).tolist() == [5, 5, 2, 2, 2]
    assert _naive_smooth(c, 20) == [5, 5, 2, 2, 2]


def _naive_filter(cloud, f: MaskFilter):
    """The released per-mask cleanup as we read it: one mask at a time, DBSCAN by a naive loop."""
    out = cloud.label.clone()
    keys = sorted({(int(a), int(b)) for a, b in zip(cloud.frame, cloud.label) if b > 0})
    frame_cut = {}
    for fr, lab in keys:
        idx = [i for i in range(cloud.num_points) if cloud.frame[i] == fr and cloud.label[i] == lab]
        xyz = cloud.xyz[idx].double().numpy()
        value = xyz[:, 2] if f.median_of == "world_z" else cloud.depth[idx].double().numpy()
        ok = len(idx) > f.min_points and (f.max_median is None or np.median(value) < f.max_median)
        if not ok:
            out[idx] = 0
            continue
        eps = f.small_eps if f.small_eps is not None and len(idx) <= 30 else f.eps
        db = naive_dbscan(xyz, eps, f.min_samples)
        names, counts = np.unique(db, return_counts=True)
        if not f.noise_as_label and names[0] == -1:
            names, counts = names[1:], counts[1:]
        top = counts.max() if counts.size else 0
        cut = f.min_fraction * top
        if f.fraction_scope == "frame":
            cut = frame_cut.setdefault(fr, cut)
        keep = set(names[(counts >= cut) & (names != -1)].tolist())
        if counts.size:
            keep.add(int(names[np.argmax(counts)]))
        for j, i in enumerate(idx):
            if int(db[j]) not in keep:
                out[i] = 0
    return out


def _clustered_cloud(seed):
    """Two frames, each with masks made of a few blobs of different sizes plus scattered points."""
    g = torch.Generator().manual_seed(seed)
    xyz, frame, label = [], [], []
    for f in range(2):
        for lab in (1, 2, 3, 4):
            sizes = torch.randint(3, 70, (3,), generator=g).tolist()
            for s in sizes:
                centre = torch.rand(3, generator=g) * 3
                xyz.append(centre + 0.05 * torch.randn(s, 3, generator=g))
                frame += [f] * s
                label += [lab] * s
            scatter = int(torch.randint(0, 30, (1,), generator=g))
            xyz.append(torch.rand(scatter, 3, generator=g) * 3)
            frame += [f] * scatter
            label += [lab] * scatter
        xyz.append(torch.rand(20, 3, generator=g) * 3)  # unlabelled points
        frame += [f] * 20
        label += [0] * 20
    xyz = torch.cat(xyz)
    n = xyz.shape[0]
    return FrameCloud(
        xyz, torch.tensor(frame), torch.arange(n), xyz[:, 1] + 0.5, torch.tensor(label)
    )


@pytest.mark.parametrize(
    "settings",
    [
        MaskFilter(),
        MaskFilter(min_points=20, max_median=1.5),
        MaskFilter(min_points=8, median_of="depth", max_median=2.5, small_eps=0.5),
        MaskFilter(min_points=20, fraction_scope="frame"),
        MaskFilter(min_points=20, noise_as_label=False, max_median=None),
        MaskFilter(min_points=10, min_fraction=0.0, eps=0.08, min_samples=3),
    ],
    ids=["released", "height", "replica-ish", "frame-scope", "noise-off", "keep-all"],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filter_frame_masks_matches_naive_loop(settings, seed):
    cloud = _clustered_cloud(seed)
    got = filter_frame_masks(cloud, **settings.asdict())
    assert got.tolist() == _naive_filter(cloud, settings).tolist()
    assert bool(((got == 0) | (got == cloud.label)).all())


def test_filter_keeps_the_noise_when_it_is_the_largest_label():
    # One mask of 60 scattered points (all noise at eps 0.1) and one 6-point blob: the released
    # code keeps the noise (argmax over its labels, which start at -1) and drops the blob.
    g = torch.Generator().manual_seed(0)
    xyz = torch.cat([torch.rand(60, 3, generator=g) * 10, torch.rand(6, 3, generator=g) * 0.01])
    c = FrameCloud(
        xyz,
        torch.zeros(66, dtype=torch.long),
        torch.arange(66),
        torch.ones(66),
        torch.ones(66, dtype=torch.long),
    )
    released = filter_frame_masks(c, max_median=None)
    assert released[:60].tolist() == [1] * 60 and released[60:].tolist() == [0] * 6
    fixed = filter_frame_masks(c, max_median=None, noise_as_label=False)
    assert fixed[:60].tolist() == [0] * 60 and fixed[60:].tolist() == [1] * 6


def test_cleanup_steps_compose_in_the_lift():
    points, labels, depth, poses = _scene(seed=6, n=600)
    cloud = unproject_labels(labels, depth, K, poses)
    cloud = voxelize_frame_cloud(cloud, 0.05)
    cloud = cloud._replace(label=smooth_frame_labels(cloud, 4))
    f = MaskFilter(min_points=5, eps=0.2, min_samples=2, max_median=None)
    cloud = cloud._replace(label=filter_frame_masks(cloud, **f.asdict()))
    cloud = cloud.select(cloud.label > 0)
    near = attach_to_scene(points, cloud, K, poses, SIZE, 0.05)
    lab = cloud.label[near.source]
    expected = {(int(a), int(b), int(c)) for a, b, c in zip(near.frame, lab, near.point) if b > 0}
    out = lift_masks_by_unprojection(
        points, labels, depth, K, poses, 0.05,
        voxel_size=0.05, smooth_k=4, mask_filter=f, drop_unlabelled=True,
    )  # fmt: skip
    assert _pairs(out) == expected and len(expected) > 10


# --------------------------------------------------------------------------- errors


def test_errors():
    points, labels, depth, poses = _scene()
    with pytest.raises(InputError, match=r"\(B, H, W\)"):
        lift_masks_by_unprojection(points, labels[0], depth[0], K, poses)
    with pytest.raises(InputError, match="integer image"):
        lift_masks_by_unprojection(points, labels.float(), depth, K, poses)
    with pytest.raises(InputError, match=">= 0"):
        lift_masks_by_unprojection(points, labels - 1, depth, K, poses)
    with pytest.raises(InputError, match="radius"):
        lift_masks_by_unprojection(points, labels, depth, K, poses, radius=0.0)
    with pytest.raises(InputError, match="smooth_k"):
        lift_masks_by_unprojection(points, labels, depth, K, poses, smooth_k=-1)
    with pytest.raises(InputError, match="voxel_size"):
        lift_masks_by_unprojection(points, labels, depth, K, poses, voxel_size=0.0)
    with pytest.raises(InputError, match=r"points must be \(N, 3\)"):
        lift_masks_by_unprojection(points[:, :2], labels, depth, K, poses)
    with pytest.raises(InputError, match="K must be"):
        lift_masks_by_unprojection(points, labels, depth, torch.eye(3)[None].repeat(3, 1, 1), poses)
    cloud = unproject_labels(labels, depth, K, poses)
    for bad, match in [
        ({"median_of": "height"}, "median_of"),
        ({"fraction_scope": "scene"}, "fraction_scope"),
        ({"eps": 0.0}, "eps"),
        ({"min_samples": 0}, "min_samples"),
        ({"min_fraction": 1.5}, "min_fraction"),
        ({"small_eps": -1.0}, "small_eps"),
    ]:
        with pytest.raises(InputError, match=match):
            filter_frame_masks(cloud, **bad)
    with pytest.raises(InputError, match="smoothing k"):
        smooth_frame_labels(cloud, 0)
    with pytest.raises(InputError, match="depth_range"):
        points_near_frustum(points, K, poses, SIZE, torch.zeros(3, 2), 0.1)


def test_empty_inputs():
    points, labels, _, poses = _scene()
    out = lift_masks_by_unprojection(points, labels, torch.zeros(2, *SIZE), K, poses)
    assert out.num_masks == 0 and out.point_idx.numel() == 0
    out = lift_masks_by_unprojection(
        points, torch.zeros_like(labels), torch.ones(2, *SIZE), K, poses,
        voxel_size=0.03, smooth_k=20, mask_filter=MaskFilter(), drop_unlabelled=True,
    )  # fmt: skip
    assert out.num_masks == 0


def _release_camera2world(depth_mm, k, pose):
    """The released ``camera2world`` as we read it (utils/depth_pc_util.py): uint16 depth / 1000
    in float64, raster order, ``(u - cx) * d / fx``, ``np.dot`` with the pose's transpose.
    (Consistency with our reading; scripts/fidelity/ovmap_release.py runs the release itself.)"""
    h, w = depth_mm.shape
    x, y = np.meshgrid(np.linspace(0, w - 1, w), np.linspace(0, h - 1, h))
    uvd = np.stack([x, y, depth_mm / 1000.0], axis=-1).reshape(-1, 3)
    uvd = uvd[uvd[:, 2] != 0]
    pts = np.ones((uvd.shape[0], 4))
    pts[:, 0] = (uvd[:, 0] - k[0, 2]) * uvd[:, 2] / k[0, 0]
    pts[:, 1] = (uvd[:, 1] - k[1, 2]) * uvd[:, 2] / k[1, 1]
    pts[:, 2] = uvd[:, 2]
    return np.dot(pts, np.transpose(pose))[:, :3]


def test_float64_unprojection_is_the_released_arithmetic_bit_for_bit():
    g = np.random.default_rng(4)
    depth_mm = g.integers(300, 4000, size=(2, *SIZE)).astype(np.uint16)
    depth_mm[g.random(depth_mm.shape) < 0.2] = 0
    depth = torch.from_numpy(depth_mm.astype(np.float32) / np.float32(1000))  # as the loaders
    labels = torch.from_numpy(g.integers(0, 4, size=(2, *SIZE)).astype(np.int32))
    poses = _poses()
    k = torch.tensor([[577.59, 0, 318.9], [0, 578.73, 242.68], [0, 0, 1]])
    cloud = unproject_labels(labels, depth, k, poses, precision="float64", depth_scale=1000)
    assert cloud.xyz.dtype == torch.float64 and cloud.depth.dtype == torch.float64
    for b in range(2):
        want = _release_camera2world(depth_mm[b], k.double().numpy(), poses[b].double().numpy())
        got = cloud.xyz[cloud.frame == b].numpy()
        assert np.array_equal(got, want)  # bit for bit, not merely close
        assert np.array_equal(
            cloud.depth[cloud.frame == b].numpy(), depth_mm[b][depth_mm[b] > 0] / 1000.0
        )
    # Without the scale the float32 depth is taken as it is (off by float32 rounding), and the
    # float32 path agrees with both to float32 precision.
    loose = unproject_labels(labels, depth, k, poses, precision="float64")
    assert not torch.equal(loose.xyz, cloud.xyz)
    f32 = unproject_labels(labels, depth, k, poses)
    assert f32.xyz.dtype == torch.float32 and torch.equal(f32.pixel, cloud.pixel)
    assert torch.equal(f32.label, cloud.label)
    assert torch.allclose(f32.xyz.double(), cloud.xyz, atol=2e-6)


def test_float64_lift_attaches_like_float32_here_and_refuses_bad_settings():
    points, labels, depth, poses = _scene(seed=3)
    a = lift_masks_by_unprojection(points, labels, depth, K, poses, voxel_size=0.03, smooth_k=4)
    b = lift_masks_by_unprojection(
        points, labels, depth, K, poses, voxel_size=0.03, smooth_k=4, precision="float64"
    )
    assert b.point_idx.dtype == torch.int64 and b.mask_idx.numel() > 0
    assert a.point_idx.shape[0] == pytest.approx(b.point_idx.shape[0], rel=0.05)
    with pytest.raises(InputError, match="precision"):
        unproject_labels(labels, depth, K, poses, precision="float16")
    with pytest.raises(InputError, match="depth_scale"):
        unproject_labels(labels, depth, K, poses, precision="float64", depth_scale=0)


def test_lift_stage_checks_precision_and_depth_scale():
    from ovmap.stages.lift import UnprojectLiftStage

    assert UnprojectLiftStage(precision="float64", depth_scale=1000).precision == "float64"
    with pytest.raises(InputError, match=r"lift\.precision must be one of float32, float64"):
        UnprojectLiftStage(precision="double")
    with pytest.raises(InputError, match=r"lift\.depth_scale"):
        UnprojectLiftStage(precision="float64", depth_scale=-1.0)


def test_hash_voxel_order_keeps_the_same_points_in_the_released_voxelize_order():
    """``order="hash"``: each frame's kept points (the same ones) listed as the released
    ``Voxelize`` lists them, by ascending FNV hash of the frame-shifted voxel
    (``ovmap.ops.sam3d.voxel_hash``; consistency with our reading of its class)."""
    from ovmap.ops.sam3d import voxel_hash

    _, labels, depth, poses = _scene(seed=5)
    cloud = unproject_labels(labels, depth, K, poses, precision="float64")
    pixel = voxelize_frame_cloud(cloud, 0.03)
    hashed = voxelize_frame_cloud(cloud, 0.03, order="hash")
    assert torch.equal(hashed.frame, pixel.frame)  # frame by frame
    for b in range(2):
        a, h = pixel.pixel[pixel.frame == b], hashed.pixel[hashed.frame == b]
        assert sorted(a.tolist()) == sorted(h.tolist()) and not torch.equal(a, h)
        xyz = hashed.xyz[hashed.frame == b]
        cell = torch.floor(xyz / 0.03).long()
        key = voxel_hash(cell - cell.min(dim=0).values).numpy().astype(np.uint64)
        assert bool((key[1:] >= key[:-1]).all())  # unsigned ascending, as np.argsort of uint64
    with pytest.raises(InputError, match="voxel order"):
        voxelize_frame_cloud(cloud, 0.03, order="random")
