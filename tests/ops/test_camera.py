"""Camera geometry: unproject → project round trip and error messages."""

import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.camera import look_at, project_to_cameras, unproject_depth


def _K(fx=50.0, cx=15.5, cy=11.5):
    return torch.tensor([[fx, 0, cx], [0, fx * 1.1, cy], [0, 0, 1]])


def test_unproject_then_project_returns_pixel_grid():
    g = torch.Generator().manual_seed(0)
    depth = 0.5 + 3 * torch.rand(2, 24, 32, generator=g)
    poses = torch.stack(
        [
            look_at(torch.tensor([1.0, -2, 1.5]), torch.zeros(3)),
            look_at(torch.tensor([-1.0, 2, 1.0]), torch.tensor([0.0, 0, 0.5])),
        ]
    )
    world = unproject_depth(depth, _K(), poses)  # (2, H, W, 3)
    for b in range(2):
        proj = project_to_cameras(world[b].reshape(-1, 3), _K(), poses[b : b + 1])
        v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
        assert torch.allclose(proj.uv[0, :, 0], u.reshape(-1), atol=1e-3)
        assert torch.allclose(proj.uv[0, :, 1], v.reshape(-1), atol=1e-3)
        assert torch.allclose(proj.z[0], depth[b].reshape(-1), atol=1e-4)


def test_look_at_is_a_rotation_with_opencv_axes():
    T = look_at(torch.tensor([0.0, -3, 1]), torch.tensor([0.0, 0, 1]))
    R = T[:3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)
    assert torch.allclose(T[:3, 2], torch.tensor([0.0, 1, 0]))  # z forward
    assert T[2, 1] < 0  # image y points down (away from world up)


def test_errors_name_the_shape():
    with pytest.raises(InputError, match=r"depth must be \(B, H, W\); got \(4, 5\)"):
        unproject_depth(torch.ones(4, 5), _K(), torch.eye(4)[None])
    with pytest.raises(InputError, match="K must be"):
        unproject_depth(
            torch.ones(2, 4, 5), torch.eye(3)[None].repeat(3, 1, 1), torch.eye(4).repeat(2, 1, 1)
        )
    with pytest.raises(InputError, match=r"points must be \(N, 3\)"):
        project_to_cameras(torch.ones(4, 2), _K(), torch.eye(4)[None])


def test_projection_matches_kornia():
    from kornia.geometry.camera import project_points
    from kornia.geometry.linalg import inverse_transformation, transform_points

    g = torch.Generator().manual_seed(2)
    points = torch.rand(500, 3, generator=g) * 4
    poses = torch.stack(
        [
            look_at(torch.tensor([2.0, -3, 1.5]), torch.tensor([2.0, 2, 1.0])),
            look_at(torch.tensor([-1.0, 1, 2.0]), torch.tensor([2.0, 2, 0.5])),
        ]
    )
    K = torch.stack([_K(), _K(fx=80.0)])
    ours = project_to_cameras(points, K, poses)
    cam = transform_points(inverse_transformation(poses), points[None].expand(2, -1, -1))
    ref = project_points(cam, K[:, None])
    front = cam[..., 2] > 0.1
    assert torch.allclose(ours.uv[front], ref[front], atol=1e-3)
    assert torch.allclose(ours.z, cam[..., 2], atol=1e-5)
