"""VoxelCloud (ovmap.ops.voxelmap): the cloud live mapping grows from depth frames."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from ovmap.errors import InputError
from ovmap.ops.voxelmap import VoxelCloud, voxel_keys
from ovmap.synthetic import make_synthetic_scene

K = torch.tensor([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])


def _wall(depth_m=2.0, h=48, w=64):
    return torch.full((h, w), depth_m)


def test_points_are_voxel_means_and_ids_stay_as_the_cloud_grows():
    cloud = VoxelCloud(voxel=0.05, stride=1, max_depth=5.0)
    first = cloud.integrate(_wall(), K, torch.eye(4))
    pts0 = cloud.points.clone()
    assert first == cloud.num_points > 0
    # every sample lies on the plane z = 2, so every mean does too, inside its own voxel
    assert torch.allclose(pts0[:, 2], torch.full((first,), 2.0))
    keys = voxel_keys(pts0.double(), 0.05)
    assert keys.unique().numel() == first  # one point per voxel
    # the same view again adds samples, not points, and moves no point
    assert cloud.integrate(_wall(), K, torch.eye(4)) == 0
    assert torch.allclose(cloud.points, pts0, atol=1e-6)
    # a camera moved sideways: the old points keep their ids (rows), new ones come after
    pose = torch.eye(4)
    pose[0, 3] = 1.0
    new = cloud.integrate(_wall(), K, pose)
    assert new > 0 and cloud.num_points == first + new
    torch.testing.assert_close(cloud.points[:first, 2], pts0[:, 2])
    old_x = cloud.points[:first, 0]
    assert bool((old_x >= pts0[:, 0] - 0.05).all())  # shared voxels' means move within a voxel
    assert cloud.counts.sum().item() == 3 * 48 * 64


def test_stride_max_depth_and_invalid_pixels():
    depth = _wall()
    depth[:, :32] = 0  # invalid
    depth[:10, 32:] = 9.0  # beyond max_depth
    depth[10, 40] = float("nan")
    cloud = VoxelCloud(voxel=0.01, stride=2, max_depth=4.0)
    cloud.integrate(depth, K, torch.eye(4))
    samples = ((depth[::2, ::2] > 0) & (depth[::2, ::2] <= 4)).sum().item()
    assert cloud.counts.sum().item() == samples
    assert float(cloud.points[:, 0].min()) > -0.01  # the left half (u < 32) was invalid
    assert cloud.integrate(torch.zeros(48, 64), K, torch.eye(4)) == 0


def test_colour_is_sampled_through_the_colour_intrinsics_and_view_dirs_face_the_camera():
    h, w = 48, 64
    rgb = torch.zeros(2 * h, 2 * w, 3, dtype=torch.uint8)
    rgb[:, w:] = torch.tensor([200, 10, 30], dtype=torch.uint8)  # right half of the colour image
    rgb_K = K.clone()
    rgb_K[:2] *= 2
    rgb_K[0, 2], rgb_K[1, 2] = 63.5, 47.5  # pixel centres kept aligned
    cloud = VoxelCloud(voxel=0.02, stride=1)
    cloud.integrate(_wall(), K, torch.eye(4), rgb, rgb_K)
    right = cloud.points[:, 0] > 0.03
    left = cloud.points[:, 0] < -0.03
    assert (cloud.colors[right] == torch.tensor([200, 10, 30], dtype=torch.uint8)).all()
    assert (cloud.colors[left] == 0).all()
    dirs = torch.nn.functional.normalize(cloud.view_dirs, dim=1)
    expect = torch.nn.functional.normalize(-cloud.points, dim=1)  # the camera is at the origin
    assert float((dirs * expect).sum(1).min()) > 0.999


def test_a_synthetic_room_grows_onto_its_surfaces():
    scene = make_synthetic_scene("tiny", seed=0, frames=6)
    cloud = VoxelCloud(voxel=0.02, stride=2)
    sizes = []
    for f in scene.frames:
        cloud.integrate(f.depth, f.K, f.cam_to_world, f.rgb, f.rgb_K)
        sizes.append(cloud.num_points)
    assert sizes == sorted(sizes) and sizes[0] > 1000
    d, _ = cKDTree(scene.points.numpy()).query(cloud.points.numpy())
    # the preset's depth noise (σ = 2 mm · z²) and 2 cm voxels: most points within a voxel
    assert np.percentile(d, 90) < 0.02 and np.percentile(d, 99) < 0.05
    assert cloud.nbytes() > 0


def test_bad_arguments_and_far_points():
    with pytest.raises(InputError, match="voxel"):
        VoxelCloud(voxel=0)
    with pytest.raises(InputError, match="stride"):
        VoxelCloud(stride=0)
    with pytest.raises(InputError, match="max_depth"):
        VoxelCloud(max_depth=-1)
    pose = torch.eye(4)
    pose[0, 3] = 1e6  # a pose in millimetres
    with pytest.raises(InputError, match="from the world origin"):
        VoxelCloud(max_depth=math.inf).integrate(_wall(), K, pose)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_far_points_are_refused_by_both_backends(backend):
    pose = torch.eye(4)
    pose[0, 3] = 1e6
    cloud = VoxelCloud(max_depth=math.inf, backend=backend)
    with pytest.raises(InputError, match="from the world origin"):
        cloud.integrate(_wall(), K, pose)
    assert cloud.num_points == 0


def test_backend_is_checked():
    with pytest.raises(
        InputError, match=r"live.cloud.backend must be one of auto, numba, torch; got 'fast'"
    ):
        VoxelCloud(backend="fast")
    with pytest.raises(InputError, match="backend='numba' grows a cloud on the CPU"):
        VoxelCloud(device="cuda", backend="numba")
    assert VoxelCloud().backend == "numba" and VoxelCloud(backend="torch").backend == "torch"


def _integrate_naive(state: dict, frame, known, voxel, stride, max_depth, surface_tol) -> int:
    """``VoxelCloud.integrate`` as a loop over the pixels with a dict of voxels, in Python
    floats: each sample's IEEE operations in the order the docstring's maths gives them, the
    frame's samples of a voxel summed in pixel order, fresh voxels numbered in key order."""
    depth = frame.depth.double().tolist()
    kd = None if known is None or surface_tol is None else known.double().tolist()
    k = frame.K.double().tolist()
    kc = k if frame.rgb_K is None else frame.rgb_K.double().tolist()
    pose = frame.cam_to_world.double().tolist()
    rgb = frame.rgb.tolist()
    hc, wc = len(rgb), len(rgb[0])
    fx, fy, cx, cy = k[0][0], k[1][1], k[0][2], k[1][2]
    seen: dict[tuple, list] = {}  # voxel → [count, wsum, sum xyz, view xyz, rgb, unexplained]
    for y in range(0, len(depth), stride):
        for x in range(0, len(depth[0]), stride):
            z = depth[y][x]
            if not (z > 0 and z <= max_depth and math.isfinite(z)):
                continue
            explained = kd is not None and kd[y][x] > 0 and abs(z - kd[y][x]) <= surface_tol
            c = [(x - cx) / fx * z, (y - cy) / fy * z, z]
            world = [c[0] * r[0] + c[1] * r[1] + c[2] * r[2] + r[3] for r in pose[:3]]
            cell = tuple(math.floor(p / voxel) for p in world)
            acc = seen.setdefault(cell, [0, 0.0, [0.0] * 3, [0.0] * 3, [0.0] * 3, False])
            inv = 1.0 / max(z, 0.1)
            weight = (inv * inv) * (inv * inv)
            to_cam = [pose[j][3] - world[j] for j in range(3)]
            norm = max(math.sqrt(sum(d * d for d in to_cam)), 1e-12)
            uc = min(max(round(c[0] / z * kc[0][0] + kc[0][2]), 0), wc - 1)
            vc = min(max(round(c[1] / z * kc[1][1] + kc[1][2]), 0), hc - 1)
            acc[0] += 1
            acc[1] += weight
            for j in range(3):
                acc[2][j] += world[j] * weight
                acc[3][j] += to_cam[j] / norm
                acc[4][j] += float(rgb[vc][uc][j])
            acc[5] |= not explained
    ids = state["ids"]
    fresh = sorted(cell for cell, acc in seen.items() if cell not in ids and acc[5])
    for cell in fresh:
        ids[cell] = len(ids)
        state["points"].append([0, 0.0, [0.0] * 3, [0.0] * 3, [0.0] * 3])
    for cell, acc in seen.items():
        if cell in ids:
            point = state["points"][ids[cell]]
            point[0] += acc[0]
            point[1] += acc[1]
            for j in (2, 3, 4):
                point[j] = [a + b for a, b in zip(point[j], acc[j])]
    return len(fresh)


def _stream(frames, clouds, naive=None, render=True):
    """Integrates ``frames`` into every cloud (and the naive state), each frame with the known
    surface rendered from the first cloud as live mapping renders it; returns what each made."""
    from ovmap.ops.depth import render_synthetic_depth

    made = []
    first = clouds[0]
    for f in frames:
        known = None
        if render and first.num_points:
            known = render_synthetic_depth(
                first.points, f.K[None], f.cam_to_world[None], f.image_size, first.voxel
            )[0]
        made.append(
            [c.integrate(f.depth, f.K, f.cam_to_world, f.rgb, f.rgb_K, known) for c in clouds]
        )
        if naive is not None:
            made[-1].append(
                _integrate_naive(
                    naive, f, known, first.voxel, first.stride, first.max_depth, first.surface_tol
                )
            )
    return made


def _buffers(cloud):
    n = cloud.num_points
    return [t[:n] for t in (cloud._sum, cloud._wsum, cloud._view_sum, cloud._rgb_sum, cloud._count)]


@pytest.mark.parametrize(
    "settings, colour_scale",
    [({"voxel": 0.03, "stride": 3}, 1), ({"voxel": 0.05, "stride": 4, "surface_tol": None}, 2)],
)
def test_the_kernel_and_the_tensor_ops_equal_a_loop_over_the_pixels(settings, colour_scale):
    from ovmap.testing import upscale_color

    scene = make_synthetic_scene("tiny", seed=0, frames=4)
    if colour_scale > 1:
        scene = upscale_color(scene, colour_scale)  # colour through its own intrinsics
    fast = VoxelCloud(**settings, backend="numba")
    tensor = VoxelCloud(**settings, backend="torch")
    naive = {"ids": {}, "points": []}
    made = _stream([scene.frames[i] for i in range(4)], [fast, tensor], naive)
    assert all(len(set(m)) == 1 for m in made) and sum(m[0] for m in made) == fast.num_points
    assert made[1][0] > 0  # later frames add points beside those the cloud's surface explains
    for a, b in zip(_buffers(fast), _buffers(tensor), strict=True):
        assert torch.equal(a, b)
    points = naive["points"]
    expect = [
        torch.tensor([[float(p[j][i]) for i in range(3)] for p in points], dtype=torch.float64)
        for j in (2, 3, 4)
    ]
    sums, wsum, view, rgb, count = _buffers(fast)
    assert torch.equal(count, torch.tensor([p[0] for p in points]))
    assert torch.equal(wsum, torch.tensor([p[1] for p in points], dtype=torch.float64))
    for got, want in zip((sums, view, rgb), expect, strict=True):
        assert torch.equal(got, want)


def _integrate_before(cloud, depth, K, cam_to_world, rgb=None, rgb_K=None, known=None) -> int:
    """The tensor ops of ``integrate`` before the numba kernel (a GEMM for the pose, ``** 4``
    and ``F.normalize``: both now write their multiplies and square root out), kept to show
    what a user sees did not move. ``cloud`` has the torch backend."""
    h, w = depth.shape
    u, v = cloud._grid(h, w)
    d = depth[:: cloud.stride, :: cloud.stride].to(torch.float64)
    valid = (d > 0) & (d <= cloud.max_depth) & torch.isfinite(d)
    explained = torch.zeros_like(valid)
    if known is not None and cloud.surface_tol is not None:
        kd = known[:: cloud.stride, :: cloud.stride].to(torch.float64)
        explained = (kd > 0) & ((d - kd).abs() <= cloud.surface_tol)
    z, u, v, explained = d[valid], u[valid], v[valid], explained[valid]
    Kd = K.to(torch.float64)
    cam = torch.stack([(u - Kd[0, 2]) / Kd[0, 0] * z, (v - Kd[1, 2]) / Kd[1, 1] * z, z], dim=1)
    pose = cam_to_world.to(torch.float64)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    uniq, inv = torch.unique(voxel_keys(world, cloud.voxel), return_inverse=True)
    m = uniq.shape[0]
    pos = torch.searchsorted(cloud._keys, uniq).clamp_max(max(cloud._keys.shape[0] - 1, 0))
    hit = cloud._keys[pos] == uniq if cloud._keys.numel() else torch.zeros(m, dtype=torch.bool)
    unexplained = torch.zeros(m, dtype=torch.bool)
    unexplained[inv[~explained]] = True
    keep_voxel = hit | unexplained
    keep = keep_voxel[inv]
    old = keep_voxel.nonzero().squeeze(1)
    remap = torch.full((m,), -1, dtype=torch.int64)
    remap[old] = torch.arange(old.numel())
    uniq, hit, pos = uniq[old], hit[old], pos[old]
    inv = remap[inv[keep]]
    world, cam, z = world[keep], cam[keep], z[keep]
    m = uniq.shape[0]
    weight = (1.0 / z.clamp_min(0.1)) ** 4
    sums = torch.zeros((m, 3), dtype=torch.float64).index_add_(0, inv, world * weight[:, None])
    wsums = torch.zeros(m, dtype=torch.float64).index_add_(0, inv, weight)
    to_cam = torch.nn.functional.normalize(pose[:3, 3] - world, dim=1)
    view_sums = torch.zeros_like(sums).index_add_(0, inv, to_cam)
    rgb_sums = torch.zeros_like(sums).index_add_(0, inv, cloud._sample_colour(rgb, Kd, rgb_K, cam))
    ids = torch.empty(m, dtype=torch.int64)
    ids[hit] = cloud._ids[pos[hit]]
    fresh = (~hit).nonzero().squeeze(1)
    n_new = int(fresh.numel())
    ids[fresh] = cloud.num_points + torch.arange(n_new)
    cloud._grow(cloud.num_points + n_new)
    cloud._sum.index_add_(0, ids, sums)
    cloud._wsum.index_add_(0, ids, wsums)
    cloud._rgb_sum.index_add_(0, ids, rgb_sums)
    cloud._view_sum.index_add_(0, ids, view_sums)
    cloud._count.index_add_(0, ids, torch.bincount(inv, minlength=m))
    keys = torch.cat([cloud._keys, uniq[fresh]])
    order = torch.argsort(keys)
    cloud._keys, cloud._ids = keys[order], torch.cat([cloud._ids, ids[fresh]])[order]
    cloud.num_points += n_new
    cloud._points = None
    return n_new


def test_the_kernel_gives_the_cloud_the_tensor_ops_gave_before_it():
    scene = make_synthetic_scene("tiny", seed=0)
    before = VoxelCloud(backend="torch")
    before.integrate = lambda *a: _integrate_before(before, *a)
    now = VoxelCloud()
    assert now.backend == "numba"
    made = _stream([scene.frames[i] for i in range(len(scene.frames))], [before, now])
    assert all(a == b for a, b in made) and now.num_points > 10_000
    assert torch.equal(now.points, before.points)
    assert torch.equal(now.colors, before.colors)
    assert torch.equal(now.view_dirs, before.view_dirs)
    assert torch.equal(now.counts, before.counts)
    for a, b in zip(_buffers(now), _buffers(before), strict=True):  # the sums within an ulp
        torch.testing.assert_close(a, b, rtol=1e-14, atol=0)
