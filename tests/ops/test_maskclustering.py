"""MaskClustering's own steps (``ovmap.ops.maskclustering``): against Open3D's ops the release
calls (fidelity to those ops), against brute-force loops of our reading of the release's ball
query and post-processing (consistency), and their edge cases."""

import numpy as np
import pytest
import torch

from ovmap.ops import maskclustering as mc


def _open3d():
    return pytest.importorskip("open3d", reason="open3d is the op the release calls")


def _cloud(o3d, xyz):
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(xyz)
    return pc


@pytest.mark.parametrize("seed", range(3))
def test_voxel_downsample_is_open3ds_up_to_order(seed):
    o3d = _open3d()
    rng = np.random.default_rng(seed)
    xyz = rng.random((3000, 3)) * [0.6, 0.4, 0.2] + seed
    got = mc.voxel_downsample(xyz, 0.03)
    want = np.asarray(_cloud(o3d, xyz).voxel_down_sample(0.03).points)
    assert got.shape == want.shape
    key = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    assert np.allclose(key(got), key(want), rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_dbscan_is_open3ds_cluster_dbscan(seed):
    """Labels, their numbering and the border points' cluster as Open3D gives them."""
    o3d = _open3d()
    rng = np.random.default_rng(seed)
    centres = rng.random((5, 3))
    xyz = centres[rng.integers(0, 5, 800)] + 0.05 * rng.standard_normal((800, 3))
    for eps, min_points in ((0.04, 4), (0.1, 4), (0.03, 8)):
        want = np.asarray(_cloud(o3d, xyz).cluster_dbscan(eps, min_points))
        assert mc.dbscan_open3d(xyz, eps, min_points).tolist() == want.tolist()


def test_denoise_is_the_releases_open3d_steps():
    o3d = _open3d()
    rng = np.random.default_rng(5)
    xyz = np.concatenate([rng.random((400, 3)) * 0.2, rng.random((60, 3)) * 0.05 + 1.0,
                          rng.random((15, 3)) * 3])  # fmt: skip
    pc = _cloud(o3d, xyz)
    label = np.asarray(pc.cluster_dbscan(0.04, 4)) + 1
    count = np.bincount(label)
    pc = pc.select_by_index(np.nonzero(count[label] >= 0.2 * xyz.shape[0])[0])
    pc, _ = pc.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    want = np.asarray(pc.points)
    got = mc.denoise(xyz)
    assert got.shape == want.shape and np.allclose(np.sort(got, 0), np.sort(want, 0))


def _naive_claims(scene, query, radius, k):
    """Our reading of the release: the strict box crop, then pytorch3d's ball query (first k by
    index with float32 squared distance < r²), the union of the neighbours."""
    s, q = scene.astype(np.float32), query.astype(np.float32)
    lo, hi = q.min(0), q.max(0)
    crop = np.nonzero(((s > lo) & (s < hi)).all(1))[0]
    r2 = np.float32(radius) * np.float32(radius)
    out, covered = set(), 0
    for p in q:
        d = s[crop] - p
        d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
        hit = crop[d2 < r2][:k]
        covered += hit.size > 0
        out.update(hit.tolist())
    return sorted(out), covered / q.shape[0]


@pytest.mark.parametrize("seed", range(4))
def test_claims_are_the_box_crop_and_first_k_ball_query(seed):
    rng = np.random.default_rng(seed)
    scene = (rng.random((4000, 3)) * [1.0, 0.6, 0.3]).astype(np.float32)
    scene[::7] = scene[::7].round(2)  # repeated coordinates: many points at one distance
    grid = mc.scene_grid(torch.from_numpy(scene))
    for n, k in ((50, 20), (200, 3)):
        query = rng.random((n, 3)) * [0.4, 0.3, 0.2] + 0.1
        ids, share = mc.claim_scene_points(grid, query, 0.03, k)
        want, want_share = _naive_claims(scene, query, 0.03, k)
        assert ids.tolist() == want and share == pytest.approx(want_share)


def test_frame_claims_drop_small_and_uncovered_masks_and_inf_poses():
    """A wall 1 m in front of the camera: a big mask on it claims the wall's points, a mask
    of 20 pixels is too small, a mask in front of nothing claims nothing (coverage 0)."""
    h, w = 48, 64
    K = torch.tensor([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    ys, xs = torch.meshgrid(
        torch.linspace(-0.6, 0.6, 61), torch.linspace(-0.8, 0.8, 81), indexing="ij"
    )
    g = torch.Generator().manual_seed(0)
    bump = 0.004 * (torch.rand(xs.shape, generator=g) - 0.5)  # the box crop is strict: a wall
    wall = torch.stack([xs, ys, 1 + bump], -1).reshape(-1, 3)  # at one exact z has no inside
    grid = mc.scene_grid(wall)
    depth = 1 + 0.004 * (torch.rand(h, w, generator=g) - 0.5)
    labels = torch.zeros(h, w, dtype=torch.int64)
    labels[10:30, 10:40] = 3
    labels[40:44, 50:55] = 5  # 20 pixels
    labels[0:10, 50:64] = 7
    depth[0:10, 50:64] = 3.0  # behind the wall: no scene point within 3 cm
    fc = mc.frame_claims(grid, labels, depth, K, torch.eye(4))
    assert fc.mask_ids == [3] and fc.coverage[0] > 0.9
    xyz = wall[fc.points[0]]
    assert (xyz[:, 2] - 1).abs().max() < 0.003 and xyz[:, 0].min() > -0.6 and xyz[:, 0].max() < 0.25
    pose = torch.eye(4)
    pose[0, 0] = float("-inf")
    assert mc.frame_claims(grid, labels, depth, K, pose).mask_ids == []


def test_split_filter_and_containment_by_hand():
    """Two blobs claimed by three masks of three frames: each blob is a piece; the far blob
    holds one mask only and is dropped; a point claimed by the node's observer frames less than
    half the time is filtered."""
    xyz = np.concatenate([np.random.default_rng(0).random((30, 3)) * 0.1,
                          np.random.default_rng(1).random((10, 3)) * 0.1 + 5])  # fmt: skip
    blob, far = np.arange(30), np.arange(30, 40)
    masks = [np.concatenate([blob, far[:5]]), blob[:29], blob]
    frame = np.array([0, 1, 2])
    # point 29 is claimed in frame 2 (and frame 0) only; frame 1's mask leaves it out
    seen = np.concatenate([masks[0], masks[1], masks[2]])
    seen_frames = np.repeat(frame, [m.size for m in masks])
    objs = mc.split_and_filter(np.arange(3), frame, masks, frame, seen, seen_frames, xyz)
    assert len(objs) == 1
    o = objs[0]
    assert o.points.tolist() == blob.tolist()  # 29: 2 of 2 observer claims, kept (> 0.5)
    assert [m for m, _ in o.masks] == [0, 1, 2]
    assert o.masks[1][1] == pytest.approx(29 / 30)
    # frame 1 does not observe: point 29's ratio stays 2/2, the others' 2/2 too
    objs2 = mc.split_and_filter(
        np.arange(3), np.array([0, 2]), masks, frame, seen, seen_frames, xyz
    )
    assert objs2[0].points.tolist() == blob.tolist()
    assert mc.split_and_filter(np.arange(1), frame, masks, frame, seen, seen_frames, xyz) == []


def test_remove_contained_order_rules():
    box = np.array([[0.0, 0, 0], [1, 1, 1]])
    far = box + 10
    a = mc.MCObject(np.arange(20), box, [])
    b = mc.MCObject(np.arange(9), box, [])  # 100 % inside a (a 45 % inside b): b dropped
    c = mc.MCObject(np.arange(100, 110), box, [])  # disjoint
    d = mc.MCObject(np.arange(20), far, [])  # same points, boxes apart: never compared
    assert mc.remove_contained([a, b, c, d]) == [0, 2, 3]
    assert mc.remove_contained([b, a]) == [1]  # b first: 100 % of it in a, b goes
    e = mc.MCObject(np.arange(18), box, [])  # a 90 % in e: the earlier, a, goes ...
    assert mc.remove_contained([a, e, b]) == [1]  # ... and still drops b, which lies in a
