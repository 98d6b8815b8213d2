"""Point splatting against a naive per-point z-buffer loop, closing, plane depth and pinholes.

Every behaviour test runs on both implementations (``backend``: the torch tensor ops and the
numba CPU kernel); ``test_backends_agree_on_a_room`` checks them against each other. Both are
our own code: the naive loop is our reading of the splat (consistency, not fidelity to a peer).
"""

import math

import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.camera import look_at, project_to_cameras
from ovmap.ops.render import (
    BACKENDS,
    PointRender,
    quantize_splat_radius,
    render_point_depth,
    shade_points,
)

both_backends = pytest.mark.parametrize("backend", ["torch", "numba"])


def _pow2_floor(r: int) -> int:
    return 0 if r <= 0 else 1 << (r.bit_length() - 1)


def _project(points, K, pose, n):
    w2c = torch.linalg.inv(pose.double())
    p = w2c[:3, :3] @ points[n].double() + w2c[:3, 3]
    z = float(p[2])
    return z, float(K[0, 0] * p[0] / z + K[0, 2]), float(K[1, 1] * p[1] / z + K[1, 2])


def _naive(points, K, pose, h, w, radius, radius_px, max_r, near, close=False):
    """Per-point square splats with power-of-two radii; keys compared as (z, index) pairs."""
    inf = (math.inf, math.inf)
    best = [[inf] * w for _ in range(h)]
    level = {}
    for n in range(points.shape[0]):
        z, uf, vf = _project(points, K, pose, n)
        if z <= near:
            continue
        u, v = round(uf), round(vf)
        z32 = float(torch.tensor(z, dtype=torch.float32))
        r_cont = max(float(radius_px), float(K[0, 0]) * radius / z)
        r = _pow2_floor(min(math.floor(r_cont), max_r))
        level[n] = r
        for dv in range(-r, r + 1):
            for du in range(-r, r + 1):
                uu, vv = u + du, v + dv
                if 0 <= uu < w and 0 <= vv < h and (z32, n) < best[vv][uu]:
                    best[vv][uu] = (z32, n)
    if close:  # every covered pixel pushes its key over its winner's radius; keep the largest
        out = [[best[v][u] for u in range(w)] for v in range(h)]
        for v in range(h):
            for u in range(w):
                if best[v][u] == inf:
                    continue
                r = level[best[v][u][1]]
                for dv in range(-r, r + 1):
                    for du in range(-r, r + 1):
                        uu, vv = u + du, v + dv
                        if 0 <= uu < w and 0 <= vv < h and best[vv][uu] != inf:
                            out[vv][uu] = max(out[vv][uu], best[v][u])
        best = out
    depth = torch.tensor([[0.0 if k == inf else k[0] for k in row] for row in best])
    owner = torch.tensor([[-1 if k == inf else k[1] for k in row] for row in best])
    return depth, owner


def _scene(seed, n=150):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(n, 3, generator=g) * 2
    K = torch.tensor([[15.0, 0, 9.5], [0, 15.0, 7.5], [0, 0, 1]])
    pose = look_at(torch.tensor([1.0, -2.5, 1.0]), torch.tensor([1.0, 1.0, 1.0]))
    return points, K, pose


@pytest.mark.parametrize("close", [False, True])
@both_backends
def test_render_matches_naive_zbuffer(close, backend):
    points, K, pose = _scene(3)
    for radius, radius_px, max_r in (
        (0.0, 0, 3),
        (0.0, 1, 3),
        (0.05, 0, 3),
        (0.3, 0, 8),
        (0.1, 2, 5),
    ):
        out = render_point_depth(
            points,
            K,
            pose[None],
            (16, 20),
            radius=radius,
            radius_px=radius_px,
            max_radius_px=max_r,
            close=close,
            backend=backend,
        )
        d, o = _naive(points, K, pose, 16, 20, radius, radius_px, max_r, 0.05, close=close)
        assert torch.allclose(out.depth[0], d, atol=1e-6, rtol=0)  # float32 vs float64 z
        assert torch.equal(out.point_idx[0], o)


@both_backends
def test_render_batch_equals_single_frames_and_ties_go_to_lower_index(backend):
    points, K, pose = _scene(5, n=80)
    points = torch.cat([points, points[:10]])  # duplicates: equal depths, the lower index wins
    poses = torch.stack(
        [pose, look_at(torch.tensor([3.0, 1.0, 1.5]), torch.tensor([1.0, 1.0, 0.8]))]
    )
    both = render_point_depth(
        points, K, poses, (16, 20), radius=0.2, max_radius_px=8, close=True, backend=backend
    )
    for b in range(2):
        one = render_point_depth(
            points,
            K,
            poses[b : b + 1],
            (16, 20),
            radius=0.2,
            max_radius_px=8,
            close=True,
            backend=backend,
        )
        assert torch.equal(both.depth[b], one.depth[0])  # frame by frame: no GEMM ulps
        assert torch.equal(both.point_idx[b], one.point_idx[0])
    assert int(both.point_idx.max()) < 80
    # 640×480 frames are splatted one at a time inside a batch: same answer
    K2 = torch.tensor([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    both = render_point_depth(
        points, K2, poses, (480, 640), radius=0.05, max_radius_px=32, backend=backend
    )
    for b in range(2):
        one = render_point_depth(
            points, K2, poses[b : b + 1], (480, 640), radius=0.05, max_radius_px=32, backend=backend
        )
        assert torch.allclose(both.depth[b], one.depth[0], atol=1e-6, rtol=0)
        assert torch.equal(both.point_idx[b], one.point_idx[0])


def test_quantize_splat_radius_is_a_power_of_two_floor():
    r = torch.tensor([0.0, 0.99, 1.0, 1.5, 2.0, 3.99, 4.0, 7.9, 8.0, 31.0, 33.0, 1e6])
    expected = [_pow2_floor(min(math.floor(x), 24)) for x in r.tolist()]
    assert quantize_splat_radius(r, 24).tolist() == expected


def _plane_grid(spacing, width, height, centre, normal_angle_deg=0.0, spin_deg=0.0):
    """A gridded rectangle facing -Y (towards a camera on the -Y side), optionally tilted about
    its horizontal axis and spun within its plane."""
    nu, nv = round(width / spacing) + 1, round(height / spacing) + 1
    s = torch.arange(nu, dtype=torch.float64) * spacing - width / 2
    t = torch.arange(nv, dtype=torch.float64) * spacing - height / 2
    ss, tt = torch.meshgrid(s, t, indexing="ij")
    spin = math.radians(spin_deg)
    a = ss * math.cos(spin) - tt * math.sin(spin)
    c = ss * math.sin(spin) + tt * math.cos(spin)
    tilt = math.radians(normal_angle_deg)
    local = torch.stack([a, -c * math.sin(tilt), c * math.cos(tilt)], -1).reshape(-1, 3)
    normal = torch.tensor([0.0, -math.cos(tilt), -math.sin(tilt)], dtype=torch.float64)
    return (local + torch.tensor(centre, dtype=torch.float64)).float(), normal.float()


@pytest.mark.parametrize("distance", [0.5, 0.8, 1.3, 2.0, 3.0])
@pytest.mark.parametrize(("spin", "scale"), [(0.0, 1.0), (30.0, 1.5), (45.0, 1.5)])
@pytest.mark.parametrize("close", [False, True])
@both_backends
def test_no_pinholes_through_a_dense_plane(distance, spin, scale, close, backend):
    """A 2.9 cm grid 0.5 m in front of a second grid at 640×480: the front never shows holes.

    ``radius = spacing`` covers a grid whose rows run along the image axes; a grid spun in the
    image needs ``radius = √2 · spacing`` in the worst case (45°), see ``render_synthetic_depth``.
    """
    spacing, fx = 0.029, 577.87
    front, _ = _plane_grid(spacing, 0.6 * distance, 0.45 * distance, (0.0, distance, 0.0), 0, spin)
    back, _ = _plane_grid(spacing, 1.2 * distance, 0.9 * distance, (0.0, distance + 0.5, 0.0))
    points = torch.cat([back, front])
    K = torch.tensor([[fx, 0, 319.5], [0, fx, 239.5], [0, 0, 1]])
    pose = look_at(torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))
    out = render_point_depth(
        points,
        K,
        pose[None],
        (480, 640),
        radius=scale * spacing,
        max_radius_px=64,
        close=close,
        backend=backend,
    )
    # the front grid's silhouette, less half a point spacing: where its surface is certain
    proj = project_to_cameras(front, K, pose[None])
    inside = _inside_hull(proj.uv[0], 480, 640, margin=0.5 * fx * spacing / distance + 1)
    assert inside.sum() > 1000
    depth = out.depth[0][inside]
    assert bool((depth > 0).all()), "holes inside the front plane"
    assert float(depth.max()) < distance + 0.25, "the back plane shows through"


def _inside_hull(uv, h, w, margin):
    """(H, W) bool pixels inside the spun rectangle spanned by projected grid points."""
    centre = uv.mean(0)
    d = uv - centre
    # the rectangle's axes from the principal directions of the projected points
    cov = d.T @ d / len(d)
    _, vecs = torch.linalg.eigh(cov)
    a, b = d @ vecs[:, 0], d @ vecs[:, 1]
    v, u = torch.meshgrid(
        torch.arange(h, dtype=uv.dtype), torch.arange(w, dtype=uv.dtype), indexing="ij"
    )
    pa = (torch.stack([u, v], -1) - centre) @ vecs[:, 0]
    pb = (torch.stack([u, v], -1) - centre) @ vecs[:, 1]
    return (pa.abs() < a.abs().max() - margin) & (pb.abs() < b.abs().max() - margin)


@both_backends
def test_closing_trims_the_overhang_of_a_near_object(backend):
    spacing = 0.029
    front, _ = _plane_grid(spacing, 0.3, 0.3, (0.0, 0.6, 0.0))
    back, _ = _plane_grid(spacing, 2.0, 1.6, (0.0, 1.6, 0.0))
    points = torch.cat([back, front])
    K = torch.tensor([[577.87, 0, 319.5], [0, 577.87, 239.5], [0, 0, 1]])
    pose = look_at(torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))[None]
    kw = {"radius": spacing, "max_radius_px": 64}
    flat = render_point_depth(points, K, pose, (480, 640), **kw, backend=backend)
    closed = render_point_depth(points, K, pose, (480, 640), close=True, **kw, backend=backend)
    true_area = (0.3 * 577.87 / 0.6) ** 2  # pixels of the front square
    area_flat = int((flat.depth[0] < 1.0).sum())
    area_closed = int((closed.depth[0] < 1.0).sum())
    assert area_flat > 1.15 * true_area  # the plain splat overhangs by up to its radius
    assert abs(area_closed - true_area) < 0.06 * true_area
    assert bool((closed.depth[0] > 0).all())


@both_backends
def test_plane_depth_is_exact_on_a_slanted_plane(backend):
    """A floor-like grid seen up to 52° off its normal: flat splats are biased, planes not."""
    spacing, width, length, centre = 0.029, 1.5, 3.0, torch.tensor([0.0, 2.5, -1.2])
    pts, normal = _plane_grid(spacing, width, length, tuple(centre.tolist()), normal_angle_deg=-60)
    normals = normal.expand_as(pts).contiguous()
    K = torch.tensor([[144.5, 0, 79.5], [0, 144.5, 59.5], [0, 0, 1]])
    pose = look_at(torch.zeros(3), torch.tensor([0.0, 1.0, -0.6]))[None]
    # ground truth: ray-plane intersection per pixel, kept where it lands inside the grid
    v, u = torch.meshgrid(torch.arange(120.0), torch.arange(160.0), indexing="ij")
    rays = torch.stack([(u - 79.5) / 144.5, (v - 59.5) / 144.5, torch.ones_like(u)], -1)
    R = pose[0, :3, :3]
    n_cam = R.T @ normal
    truth = float(n_cam @ (R.T @ (pts[0] - pose[0, :3, 3]))) / (rays @ n_cam)  # (H, W)
    hit = (rays * truth[..., None]) @ R.T + pose[0, :3, 3] - centre  # (H, W, 3) world
    along = torch.linalg.cross(normal, torch.tensor([1.0, 0.0, 0.0]))
    inside = (hit[..., 0].abs() < width / 2 - 2 * spacing) & (
        (hit @ along).abs() < length / 2 - 2 * spacing
    )
    assert inside.sum() > 2000
    for close in (False, True):
        kw = {"radius": spacing, "max_radius_px": 32, "close": close}
        flat = render_point_depth(pts, K, pose, (120, 160), **kw, backend=backend).depth[0]
        plane = render_point_depth(
            pts, K, pose, (120, 160), normals=normals, plane_depth=True, **kw, backend=backend
        ).depth[0]
        assert bool((flat[inside] > 0).all()) and bool((plane[inside] > 0).all())
        err_flat, err_plane = (flat - truth)[inside].abs(), (plane - truth)[inside].abs()
        assert float(err_flat.max()) > 0.02  # the bias plane depth removes
        assert bool((err_plane <= err_flat + 1e-6).all())
        if close:  # the closing's winner can sit two radii off: beyond the plane's reach
            assert float((err_plane < 1e-3).float().mean()) > 0.95
        else:
            assert float(err_plane.max()) < 1e-3


@both_backends
def test_back_face_culling_keeps_working(backend):
    pts = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])  # the near one faces away
    K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
    r = render_point_depth(pts, K, torch.eye(4)[None], (3, 3), normals=normals, backend=backend)
    assert float(r.depth[0, 1, 1]) == 2.0 and int(r.point_idx[0, 1, 1]) == 1
    r = render_point_depth(
        pts, K, torch.eye(4)[None], (3, 3), normals=normals, cull_back_faces=False, backend=backend
    )
    assert int(r.point_idx[0, 1, 1]) == 0


def test_render_follows_dtype_and_checks_inputs():
    pts = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]], dtype=torch.float64)
    r = render_point_depth(pts, K, torch.eye(4, dtype=torch.float64)[None], (3, 3))
    assert r.depth.dtype == torch.float32 and r.point_idx.dtype == torch.int64
    with pytest.raises(InputError, match="points must be"):
        render_point_depth(torch.zeros(3), K, torch.eye(4)[None], (3, 3))
    with pytest.raises(InputError, match="image_size"):
        render_point_depth(pts, K, torch.eye(4)[None], (0, 3))
    with pytest.raises(InputError, match="normals"):
        render_point_depth(pts, K, torch.eye(4)[None], (3, 3), normals=torch.zeros(2, 3))
    with pytest.raises(InputError, match="near"):
        render_point_depth(pts, K, torch.eye(4)[None], (3, 3), near=0.0)
    with pytest.raises(InputError, match="unknown render backend"):
        render_point_depth(pts, K, torch.eye(4)[None], (3, 3), backend="cuda")
    with pytest.raises(InputError, match="float32 CPU"):  # float64 points need the torch path
        render_point_depth(pts, K, torch.eye(4, dtype=torch.float64)[None], (3, 3), backend="numba")
    for backend in BACKENDS:
        empty = render_point_depth(
            pts.float(), K, torch.eye(4)[None], (3, 3), near=5.0, backend=backend
        )
        assert bool((empty.depth == 0).all()) and bool((empty.point_idx == -1).all())


@pytest.mark.parametrize(
    "kw",
    [
        {"radius": 0.036, "max_radius_px": 64, "close": True, "plane_depth": True},
        {"radius": 0.036, "max_radius_px": 64, "close": False, "plane_depth": True},
        {"radius": 0.05, "radius_px": 2, "max_radius_px": 16, "close": True, "plane_depth": True},
        {"radius": 0.036, "max_radius_px": 8, "cull_back_faces": True},
        {"radius_px": 1, "max_radius_px": 4},
    ],
)
def test_backends_agree_on_a_room(kw):
    """The numba kernel (float64 projection) and the torch ops (float32) on a synthetic room at
    320×240: the same winner in all but a few pixels in ten thousand (points within a rounding
    of a pixel boundary), the same depth wherever the winner is the same (consistency)."""
    from ovmap.ops.geometry import vertex_normals
    from ovmap.synthetic import make_synthetic_scene

    scene = make_synthetic_scene("tiny", seed=1)
    normals = vertex_normals(scene.points, scene.faces)
    poses, K = scene.frames.poses()[::4], scene.frames.intrinsics()[::4]
    h, w = scene.frames[0].image_size
    a, b = (
        render_point_depth(scene.points, K, poses, (h, w), normals=normals, backend=x, **kw)
        for x in ("numba", "torch")
    )
    assert bool((a.depth > 0).float().mean() > 0.5)
    same = a.point_idx == b.point_idx
    assert float(same.float().mean()) > 0.9995
    assert torch.allclose(a.depth[same], b.depth[same], atol=1e-4, rtol=0)


def test_shade_points_background():
    K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
    r = render_point_depth(torch.tensor([[0.0, 0, 1]]), K, torch.eye(4)[None], (3, 3))
    assert isinstance(r, PointRender)
    img = shade_points(r, torch.tensor([[10, 20, 30]], dtype=torch.uint8), background=(0, 0, 0))
    assert img.shape == (1, 3, 3, 3)
    assert img[0, 1, 1].tolist() == [10, 20, 30] and img[0, 0, 0].tolist() == [0, 0, 0]
