"""Point splatting against a naive per-point z-buffer loop."""

import torch

from ovmap.ops.camera import look_at
from ovmap.ops.render import render_point_depth, shade_points


def _naive(points, K, pose, h, w, radius, radius_px, max_r, near):
    depth = torch.zeros(h, w)
    owner = torch.full((h, w), -1, dtype=torch.int64)
    w2c = torch.linalg.inv(pose)
    for n in range(points.shape[0]):
        p = w2c[:3, :3] @ points[n] + w2c[:3, 3]
        z = float(p[2])
        if z <= near:
            continue
        u = round(float(K[0, 0] * p[0] / z + K[0, 2]))
        v = round(float(K[1, 1] * p[1] / z + K[1, 2]))
        r = min(int(max(radius_px, float(K[0, 0]) * radius / z)), max_r)
        for dv in range(-r, r + 1):
            for du in range(-r, r + 1):
                uu, vv = u + du, v + dv
                if 0 <= uu < w and 0 <= vv < h and (owner[vv, uu] < 0 or z < depth[vv, uu]):
                    depth[vv, uu] = z
                    owner[vv, uu] = n
    return depth, owner


def test_render_matches_naive_zbuffer():
    g = torch.Generator().manual_seed(3)
    points = torch.rand(150, 3, generator=g) * 2
    K = torch.tensor([[15.0, 0, 9.5], [0, 15.0, 7.5], [0, 0, 1]])
    pose = look_at(torch.tensor([1.0, -2.5, 1.0]), torch.tensor([1.0, 1.0, 1.0]))
    for radius, radius_px in ((0.0, 0), (0.0, 1), (0.05, 0)):
        out = render_point_depth(
            points, K, pose[None], (16, 20), radius=radius, radius_px=radius_px, max_radius_px=3
        )
        d, o = _naive(points, K, pose, 16, 20, radius, radius_px, 3, 0.05)
        assert torch.allclose(out.depth[0], d, atol=1e-5)
        # owners agree wherever depths are not tied
        assert (out.point_idx[0] == o).float().mean() > 0.98


def test_shade_points_background():
    K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]])
    r = render_point_depth(torch.tensor([[0.0, 0, 1]]), K, torch.eye(4)[None], (3, 3))
    img = shade_points(r, torch.tensor([[10, 20, 30]], dtype=torch.uint8), background=(0, 0, 0))
    assert img.shape == (1, 3, 3, 3)
    assert img[0, 1, 1].tolist() == [10, 20, 30] and img[0, 0, 0].tolist() == [0, 0, 0]
