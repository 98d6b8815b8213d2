"""The release's dense cloud and one-pixel render: open3d's own filters, naive loops, uint16 mm."""

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.dense_cloud import (
    frame_dense_points,
    fuse_dense_cloud,
    radius_inliers,
    render_points_one_pixel,
    round_depth_mm,
    statistical_inliers,
)


def _open3d():
    return pytest.importorskip("open3d", reason="open3d is the reference these filters follow")


def _o3d_cloud(o3d, xyz: np.ndarray):
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    return cloud


def _random_clouds(seed: int = 0) -> list[np.ndarray]:
    """Uniform boxes, dense clusters with sparse outliers, a noisy plane, repeated points."""
    rng = np.random.default_rng(seed)
    clusters = np.concatenate(
        [rng.normal(c, 0.02, (400, 3)) for c in rng.uniform(-1, 1, (4, 3))]
        + [rng.uniform(-1.5, 1.5, (60, 3))]
    )
    plane = np.c_[rng.uniform(0, 1, (3000, 2)), rng.normal(0, 0.003, 3000)]
    plane[rng.choice(3000, 40, replace=False), 2] += rng.uniform(0.05, 0.5, 40)  # flying pixels
    repeated = np.concatenate([rng.uniform(0, 0.3, (500, 3))] * 2 + [np.zeros((25, 3))])
    return [rng.uniform(0, 1, (2000, 3)), clusters, plane, repeated, rng.uniform(0, 1, (7, 3))]


def _release_unprojection(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``camera2world`` of the released code as read here (float64, depth > 0, bx = by = 0)."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return (np.c_[x, y, z, np.ones_like(z)] @ pose.T)[:, :3]


@pytest.mark.parametrize("nb_neighbors, std_ratio", [(20, 2.0), (5, 1.0), (1, 2.0), (50, 0.5)])
def test_statistical_inliers_are_open3ds(nb_neighbors, std_ratio):
    o3d = _open3d()
    for xyz in _random_clouds():
        _, ind = _o3d_cloud(o3d, xyz).remove_statistical_outlier(
            nb_neighbors=nb_neighbors, std_ratio=std_ratio
        )
        keep = statistical_inliers(torch.from_numpy(xyz), nb_neighbors, std_ratio)
        assert torch.nonzero(keep).flatten().tolist() == list(ind)


@pytest.mark.parametrize("nb_points, radius", [(20, 0.05), (3, 0.02), (1, 0.2), (30, 0.1)])
def test_radius_inliers_are_open3ds(nb_points, radius):
    o3d = _open3d()
    for xyz in _random_clouds(1):
        _, ind = _o3d_cloud(o3d, xyz).remove_radius_outlier(nb_points=nb_points, radius=radius)
        keep = radius_inliers(torch.from_numpy(xyz), nb_points, radius)
        assert torch.nonzero(keep).flatten().tolist() == list(ind)


def test_outlier_removals_at_their_edges_are_open3ds():
    """Neighbours exactly ``radius`` away, coincident neighbourhoods, one or two points."""
    o3d = _open3d()
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [2.5, 0, 0]])
    for nb in (1, 2, 3):
        _, ind = _o3d_cloud(o3d, line).remove_radius_outlier(nb_points=nb, radius=1.0)
        assert torch.nonzero(
            radius_inliers(torch.from_numpy(line), nb, 1.0)
        ).flatten().tolist() == list(ind)
    stacked = np.r_[np.zeros((5, 3)), [[1.0, 0, 0], [2, 0, 0], [3, 0, 0]]]
    for xyz in (stacked, line[:1], line[:2], np.zeros((0, 3))):
        _, ind = _o3d_cloud(o3d, xyz).remove_statistical_outlier(nb_neighbors=3, std_ratio=2.0)
        keep = statistical_inliers(torch.from_numpy(xyz), 3, 2.0)
        assert torch.nonzero(keep).flatten().tolist() == list(ind)


def _wall_frame(seed: int = 0, h: int = 48, w: int = 64):
    """A noisy depth image of a wall and a box with holes and flying pixels, and its camera."""
    rng = np.random.default_rng(seed)
    depth = np.full((h, w), 1.6) + rng.normal(0, 0.004, (h, w))
    depth[10:30, 20:40] = 1.1 + rng.normal(0, 0.004, (20, 20))  # a box in front of the wall
    depth[rng.uniform(size=(h, w)) < 0.1] = 0.0  # holes
    flying = rng.uniform(size=(h, w)) < 0.02
    depth[flying] = rng.uniform(0.3, 2.5, int(flying.sum()))
    K = np.array([[60.0, 0, w / 2 - 0.5], [0, 60.0, h / 2 - 0.5], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # looking along +y, z up
    pose[:3, 3] = [0.2, -0.5, 1.4]
    return depth.astype(np.float32), K, pose


def test_frame_dense_points_is_open3ds_chain():
    """Our per-frame chain against open3d's own filters run on the release's unprojection."""
    o3d = _open3d()
    depth, K, pose = _wall_frame()
    xyz = _release_unprojection(depth, K, pose)
    cloud = _o3d_cloud(o3d, xyz).select_by_index(np.where(xyz[:, 2] <= 2.2)[0])
    cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    cloud, _ = cloud.remove_radius_outlier(nb_points=20, radius=0.05)
    want = np.asarray(cloud.points)
    got = frame_dense_points(
        torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(pose), max_z=2.2
    )
    assert got.dtype == torch.float64 and 0 < want.shape[0] < xyz.shape[0]
    assert got.shape == want.shape
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12, rtol=0)


def test_fuse_dense_cloud_matches_naive_loop():
    """The concatenation and the distance cut, checked point by point (our reading)."""
    frames = [_wall_frame(seed) for seed in (0, 1, 2)]
    depths = torch.from_numpy(np.stack([f[0] for f in frames]))
    K = torch.from_numpy(frames[0][1])
    poses = torch.from_numpy(np.stack([f[2] for f in frames]))
    poses[2, 1, 3] += 0.3  # the third camera 30 cm back: its surfaces miss the scan
    scan = frame_dense_points(depths[0], K, poses[0], nb_points=5)[::7].float()
    got = fuse_dense_cloud(depths, K, poses, scan, distance=0.08)
    every = torch.cat([frame_dense_points(depths[i], K, poses[i]) for i in range(3)])
    s = scan.double()
    kept = [p for p in every if float((s - p).norm(dim=1).min()) <= 0.08]
    assert torch.equal(got, torch.stack(kept))
    assert 0 < got.shape[0] < every.shape[0]


def _naive_release_render(points, K, pose, h, w):
    """``render_point_cloud_to_depth_image`` and ``update_depth_image_jit`` as read here:
    numpy's inverse, homogeneous division, Python's ``round``, ``0 <= x < W``, min z."""
    inv = np.linalg.inv(pose)
    cam = np.c_[points, np.ones(len(points))] @ inv.T
    cam = cam[:, :3] / cam[:, [3]]
    img = cam @ K[:3, :3].T
    u, v, z = img[:, 0] / img[:, 2], img[:, 1] / img[:, 2], img[:, 2]
    depth = np.full((h, w), np.inf)
    for i in np.nonzero(z > 0)[0]:
        x, y = round(float(u[i])), round(float(v[i]))  # Python's round: half to even
        if 0 <= x < w and 0 <= y < h:
            depth[y, x] = min(depth[y, x], z[i])
    depth[depth == np.inf] = 0
    return depth


def test_render_points_one_pixel_matches_naive_loop():
    rng = np.random.default_rng(3)
    points = rng.uniform([-1.5, 0.5, 0.0], [1.5, 3.0, 2.5], (4000, 3))
    _, K, pose = _wall_frame()
    poses = np.stack([pose, pose @ np.diag([1.0, 1, 1, 1])])
    poses[1, :3, 3] += [0.3, -0.2, 0.1]
    got = render_points_one_pixel(
        torch.from_numpy(points), torch.from_numpy(K), torch.from_numpy(poses), (48, 64)
    )
    assert got.shape == (2, 48, 64) and got.dtype == torch.float64
    for i in range(2):
        want = _naive_release_render(points, K, poses[i], 48, 64)
        assert torch.equal(got[i] > 0, torch.from_numpy(want > 0))
        np.testing.assert_allclose(got[i].numpy(), want, rtol=1e-12, atol=0)
    assert 0.1 < float((got > 0).double().mean()) < 0.9  # holes where no point lands


def test_render_rounds_half_to_even_and_keeps_bounds():
    K = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]], dtype=torch.float64)
    # u = 2.5 → 2, 3.5 → 4, -0.5 → -0 (inside), 4.5 → 4 (farther than the 3.5), 5.0 → outside,
    # z < 0 → not drawn
    u_z = torch.tensor([[2.5, 1], [3.5, 2], [-0.5, 3], [4.5, 5], [5.0, 1], [1.0, -1]])
    pts = torch.stack([u_z[:, 0] * u_z[:, 1], torch.zeros(6), u_z[:, 1]], 1).double()
    row = render_points_one_pixel(pts, K, torch.eye(4)[None], (1, 5))[0, 0]
    assert row.tolist() == [3.0, 0.0, 1.0, 0.0, 2.0]


def test_round_depth_mm_is_the_uint16_png_round_trip():
    rng = np.random.default_rng(4)
    depth = np.r_[rng.uniform(0, 10, 10000), 0.0, 1.0, 0.0015, 2.9999999]
    png = (depth * 1000).astype(np.uint16)  # what the release writes
    got = round_depth_mm(torch.from_numpy(depth))
    assert torch.equal(got, torch.from_numpy(png / 1000.0))
    as32 = round_depth_mm(torch.from_numpy(depth).float())
    assert as32.dtype == torch.float32


def test_dense_cloud_ops_check_their_inputs():
    K = torch.eye(3)
    with pytest.raises(InputError, match="nb_neighbors must be an int >= 1"):
        statistical_inliers(torch.zeros(4, 3), nb_neighbors=0)
    with pytest.raises(InputError, match="radius must be > 0"):
        radius_inliers(torch.zeros(4, 3), radius=0.0)
    with pytest.raises(InputError, match=r"points must be an \(N, 3\) tensor; got \(4, 2\)"):
        radius_inliers(torch.zeros(4, 2))
    with pytest.raises(InputError, match="must be finite"):
        statistical_inliers(torch.full((4, 3), float("nan")))
    bad = torch.eye(4).repeat(2, 1, 1)
    bad[1, 0, 3] = float("inf")
    with pytest.raises(InputError, match=r"cam_to_world of frames \[1\] is not finite"):
        fuse_dense_cloud(torch.ones(2, 4, 4), K, bad, torch.zeros(1, 3))
    with pytest.raises(InputError, match=r"cam_to_world of frames \[1\] is not finite"):
        render_points_one_pixel(torch.zeros(1, 3), K, bad, (4, 4))
    with pytest.raises(InputError, match=r"depths must be \(B, H, W\)"):
        fuse_dense_cloud(torch.ones(4, 4), K, bad[:1], torch.zeros(1, 3))
    with pytest.raises(InputError, match="distance must be > 0"):
        fuse_dense_cloud(torch.ones(1, 4, 4), K, bad[:1], torch.zeros(1, 3), distance=0)
    with pytest.raises(InputError, match=r"K must be \(3, 3\) or \(B, 3, 3\)"):
        render_points_one_pixel(torch.zeros(1, 3), torch.eye(4), bad[:1], (4, 4))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_render_points_one_pixel_on_cuda_matches_cpu():
    rng = np.random.default_rng(5)
    points = torch.from_numpy(rng.uniform([-1.5, 0.5, 0.0], [1.5, 3.0, 2.5], (20000, 3)))
    _, K, pose = _wall_frame()
    K, pose = torch.from_numpy(K), torch.from_numpy(pose)[None]
    cpu = render_points_one_pixel(points, K, pose, (48, 64))
    gpu = render_points_one_pixel(points.cuda(), K.cuda(), pose.cuda(), (48, 64))
    assert gpu.device.type == "cuda" and torch.equal(gpu.cpu() > 0, cpu > 0)
    assert torch.allclose(gpu.cpu(), cpu, rtol=1e-12, atol=0)


def test_render_in_chunks_is_the_same():
    rng = np.random.default_rng(6)
    points = torch.from_numpy(rng.uniform([-1.5, 0.5, 0.0], [1.5, 3.0, 2.5], (5000, 3)))
    _, K, pose = _wall_frame()
    K, pose = torch.from_numpy(K), torch.from_numpy(pose)[None]
    whole = render_points_one_pixel(points, K, pose, (48, 64))
    assert torch.equal(render_points_one_pixel(points, K, pose, (48, 64), chunk=777), whole)
    with pytest.raises(InputError, match="chunk must be an int >= 1"):
        render_points_one_pixel(points, K, pose, (48, 64), chunk=0)
