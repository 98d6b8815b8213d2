"""Lifting by projection against a naive per-point loop (our reading: consistency), on both
implementations (torch tensor ops, the numba CPU kernels), and the two against each other."""

import pytest
import torch

from ovmap.ops.camera import look_at
from ovmap.ops.lift import keep_masks, lift_masks_by_projection, mask_scores


def _naive_lift(points, labels, depth, K, poses, tol):
    pairs = set()
    b, h, w = depth.shape
    for f in range(b):
        w2c = torch.linalg.inv(poses[f])
        for n in range(points.shape[0]):
            p = w2c[:3, :3] @ points[n] + w2c[:3, 3]
            if p[2] <= 0:
                continue
            u = round(float(K[0, 0] * p[0] / p[2] + K[0, 2]))
            v = round(float(K[1, 1] * p[1] / p[2] + K[1, 2]))
            if not (0 <= u < w and 0 <= v < h):
                continue
            d, lab = float(depth[f, v, u]), int(labels[f, v, u])
            if d > 0 and abs(d - float(p[2])) <= tol and lab > 0:
                pairs.add((f, lab, n))
    return pairs


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_lift_matches_naive_loop(backend):
    g = torch.Generator().manual_seed(0)
    points = torch.rand(300, 3, generator=g) * torch.tensor([2.0, 2.0, 1.0])
    K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]])
    poses = torch.stack(
        [
            look_at(torch.tensor([1.0, -2.0, 1.5]), torch.tensor([1.0, 1, 0.5])),
            look_at(torch.tensor([3.0, 1.0, 1.2]), torch.tensor([1.0, 1, 0.5])),
        ]
    )
    # Depth from the points themselves (nearest point per pixel), plus noise within tolerance.
    from ovmap.ops.render import render_point_depth

    depth = render_point_depth(points, K, poses, (18, 24)).depth
    depth = torch.where(depth > 0, depth + 0.01 * torch.randn(depth.shape, generator=g), depth)
    labels = torch.randint(0, 4, (2, 18, 24), generator=g, dtype=torch.int32)
    out = lift_masks_by_projection(
        points, labels, depth, K, poses, depth_tolerance=0.03, backend=backend
    )
    got = {
        (int(out.mask_frame[m]), int(out.mask_label[m]), int(p))
        for p, m in zip(out.point_idx, out.mask_idx)
    }
    assert got == _naive_lift(points, labels, depth, K, poses, 0.03)
    assert len(got) > 20
    for m in range(out.num_masks):
        f, lab = int(out.mask_frame[m]), int(out.mask_label[m])
        assert int(out.pixel_count[m]) == int((labels[f] == lab).sum())
        assert int(out.point_count[m]) == int((out.mask_idx == m).sum())


def test_keep_masks_and_scores():
    g = torch.Generator().manual_seed(1)
    points = torch.rand(200, 3, generator=g)
    K = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]])
    pose = look_at(
        torch.tensor([0.5, 0.5, 3.0]), torch.tensor([0.5, 0.5, 0.0]), up=torch.tensor([0.0, 1, 0])
    )[None]
    from ovmap.ops.render import render_point_depth

    depth = render_point_depth(points, K, pose, (16, 16)).depth
    labels = torch.randint(0, 5, (1, 16, 16), generator=g, dtype=torch.int32)
    out = lift_masks_by_projection(points, labels, depth, K, pose)
    keep = out.point_count >= 3
    kept = keep_masks(out, keep)
    assert kept.num_masks == int(keep.sum())
    assert torch.equal(torch.bincount(kept.mask_idx, minlength=kept.num_masks), kept.point_count)
    s = mask_scores(kept.pixel_count, kept.point_count, alpha=0.1, beta=2.0)
    assert torch.allclose(s, 0.1 * kept.pixel_count + 2.0 * kept.point_count)


def test_lift_backends_agree_on_a_room():
    """Both implementations on the synthetic room's frames and ground-truth masks: the same
    masks, and the same (mask, point) pairs but for a few in ten thousand (points within a
    float32 rounding of a pixel boundary: numba projects in float64)."""
    from ovmap.synthetic import make_synthetic_scene

    scene = make_synthetic_scene("tiny", seed=2)
    frames = [scene.frames[i] for i in range(0, len(scene.frames), 3)]
    labels = torch.stack([(f.instance_ids % 1000).to(torch.int32) for f in frames])
    depth = torch.stack([f.depth for f in frames])
    K = torch.stack([f.K for f in frames])
    poses = torch.stack([f.cam_to_world for f in frames])
    a, b = (
        lift_masks_by_projection(scene.points, labels, depth, K, poses, 0.03, backend=x)
        for x in ("numba", "torch")
    )
    assert a.point_idx.numel() > 1000
    assert torch.equal(a.mask_frame, b.mask_frame) and torch.equal(a.mask_label, b.mask_label)
    assert torch.equal(a.pixel_count, b.pixel_count)
    pairs = [set(zip(m.mask_idx.tolist(), m.point_idx.tolist(), strict=True)) for m in (a, b)]
    assert len(pairs[0] ^ pairs[1]) <= 1e-3 * len(pairs[0])
    with pytest.raises(Exception, match="float32 CPU"):
        lift_masks_by_projection(scene.points.double(), labels, depth, K, poses, backend="numba")
