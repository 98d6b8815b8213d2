"""Synthetic and supplemented depth against naive loops, the depth stage, and the tiny scene."""

import math

import pytest
import torch

from ovmap.data.types import Frame
from ovmap.errors import InputError
from ovmap.ops.camera import look_at
from ovmap.ops.depth import estimate_point_spacing, render_synthetic_depth, supplement_depth
from ovmap.ops.geometry import vertex_normals
from ovmap.stages.depth import DepthStage
from ovmap.synthetic import make_synthetic_scene

INF = (math.inf, math.inf)


def _pow2_floor(r: int) -> int:
    return 0 if r <= 0 else 1 << (r.bit_length() - 1)


def _naive_synthetic(points, normals, K, pose, h, w, spacing, scale, close, max_r=64, near=0.05):
    """Square splats (power-of-two radii), optional closing, tangent-plane depth: pixel loops."""
    w2c = torch.linalg.inv(pose.double())
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    radius = scale * spacing
    best = [[INF] * w for _ in range(h)]
    level, cam = {}, {}
    for n in range(points.shape[0]):
        p = w2c[:3, :3] @ points[n].double() + w2c[:3, 3]
        z = float(p[2])
        if z <= near:
            continue
        u, v = round(fx * float(p[0]) / z + cx), round(fy * float(p[1]) / z + cy)
        r = _pow2_floor(min(math.floor(fx * radius / z), max_r))
        level[n], cam[n] = r, p
        z32 = float(torch.tensor(z, dtype=torch.float32))
        for vv in range(v - r, v + r + 1):
            for uu in range(u - r, u + r + 1):
                if 0 <= uu < w and 0 <= vv < h and (z32, n) < best[vv][uu]:
                    best[vv][uu] = (z32, n)
    if close:
        out = [row[:] for row in best]
        for v in range(h):
            for u in range(w):
                if best[v][u] == INF:
                    continue
                r = level[best[v][u][1]]
                for vv in range(max(0, v - r), min(h, v + r + 1)):
                    for uu in range(max(0, u - r), min(w, u + r + 1)):
                        if best[vv][uu] != INF:
                            out[vv][uu] = max(out[vv][uu], best[v][u])
        best = out
    depth = torch.zeros(h, w, dtype=torch.float64)
    for v in range(h):
        for u in range(w):
            if best[v][u] == INF:
                continue
            z_win, n = best[v][u]
            depth[v, u] = z_win
            if normals is None:
                continue
            nc = w2c[:3, :3] @ normals[n].double()
            ray = torch.tensor([(u - cx) / fx, (v - cy) / fy, 1.0], dtype=torch.float64)
            denom = float(nc @ ray)
            z_plane = float(nc @ cam[n]) / denom if denom != 0 else math.inf
            if math.isfinite(z_plane) and z_plane > 0:
                lo, hi = (z_win - radius, z_win + radius / 6)
                if not close:
                    lo, hi = (z_win - radius / 6, z_win + radius)
                depth[v, u] = min(max(z_plane, lo), hi)
    return depth.float()


def _small_scene(seed):
    """A box corner (floor + two walls) and a floating square, ~2.5 cm grids, normals included."""
    s = 0.05
    g = torch.arange(0.0, 1.0 + 1e-6, s)
    a, b = torch.meshgrid(g, g, indexing="ij")
    a, b, zero = a.reshape(-1), b.reshape(-1), torch.zeros(a.numel())
    floor = torch.stack([a, b, zero], 1)
    wall_x = torch.stack([zero, a, b], 1)
    wall_y = torch.stack([a, zero + 1.0, b], 1)
    sq = torch.stack([0.3 + 0.3 * a, 0.5 + zero, 0.3 + 0.3 * b], 1)
    points = torch.cat([floor, wall_x, wall_y, sq])
    normals = torch.cat(
        [
            torch.tensor([0.0, 0, 1]).expand_as(floor),
            torch.tensor([1.0, 0, 0]).expand_as(wall_x),
            torch.tensor([0.0, -1, 0]).expand_as(wall_y),
            torch.tensor([0.0, -1, 0]).expand_as(sq),
        ]
    ).contiguous()
    g = torch.Generator().manual_seed(seed)
    points = points + 0.003 * torch.randn(points.shape, generator=g)
    K = torch.tensor([[30.0, 0, 11.5], [0, 30.0, 8.5], [0, 0, 1]])
    poses = torch.stack(
        [
            look_at(torch.tensor([0.9, -0.9, 0.9]), torch.tensor([0.4, 0.6, 0.2])),
            look_at(torch.tensor([1.2, -0.4, 0.7]), torch.tensor([0.3, 0.7, 0.3])),
        ]
    )
    return points, normals, K, poses, s


@pytest.mark.parametrize("close", [False, True])
@pytest.mark.parametrize("with_normals", [False, True])
def test_render_synthetic_depth_matches_naive_loop(close, with_normals):
    points, normals, K, poses, s = _small_scene(0)
    normals = normals if with_normals else None
    for scale in (1.0, 1.5):
        got = render_synthetic_depth(
            points, K, poses, (18, 24), s, normals=normals, splat_scale=scale, close=close
        )
        assert got.shape == (2, 18, 24) and got.dtype == torch.float32
        for b in range(2):
            want = _naive_synthetic(points, normals, K, poses[b], 18, 24, s, scale, close)
            # float32 vs float64 camera coordinates: depths agree to an ulp or so
            assert torch.allclose(got[b], want, atol=1e-5, rtol=0)
        assert float((got > 0).float().mean()) > 0.5


def _naive_supplement(raw, syn):
    out = torch.empty_like(raw)
    for idx in torch.cartesian_prod(*(torch.arange(n) for n in raw.shape)).tolist():
        d, ds = float(raw[tuple(idx)]), float(syn[tuple(idx)])
        out[tuple(idx)] = ds if (d == 0 or ds == 0) else d
    return out


def test_supplement_depth_is_equation_1():
    g = torch.Generator().manual_seed(1)
    raw = torch.rand(2, 5, 6, generator=g) * 3
    syn = torch.rand(2, 5, 6, generator=g) * 3
    raw[torch.rand(raw.shape, generator=g) < 0.3] = 0
    syn[torch.rand(syn.shape, generator=g) < 0.3] = 0
    out = supplement_depth(raw, syn)
    assert torch.equal(out, _naive_supplement(raw, syn))
    # where the cloud has no point, I_sd is 0 even though raw depth exists (eq. 1 as written)
    assert bool((out[(syn == 0) & (raw > 0)] == 0).all())
    with pytest.raises(InputError, match=r"\(B, H, W\)"):
        supplement_depth(raw[0], syn[0])
    with pytest.raises(InputError, match="one shape"):
        supplement_depth(raw, syn[:, :4])


def test_supplement_depth_rules_on_a_hand_made_image():
    """Both rules on one 2x3 image whose pixels cover every (raw, synthetic) zero pattern."""
    raw = torch.tensor([[[0.0, 1.0, 1.0], [0.0, 1.5, 2.5]]])
    syn = torch.tensor([[[2.0, 2.0, 0.0], [0.0, 1.4, 0.0]]])
    paper = supplement_depth(raw, syn, rule="paper")
    fill = supplement_depth(raw, syn, rule="fill_holes")
    assert paper.tolist() == [[[2.0, 1.0, 0.0], [0.0, 1.5, 0.0]]]  # eq. 1: no point -> 0
    assert fill.tolist() == [[[2.0, 1.0, 1.0], [0.0, 1.5, 2.5]]]  # raw kept where no point
    assert torch.equal(supplement_depth(raw, syn), paper)  # the default is the paper's
    with pytest.raises(InputError, match="paper, fill_holes"):
        supplement_depth(raw, syn, rule="raw_first")


def _naive_fill_holes(raw, syn):
    out = torch.empty_like(raw)
    for idx in torch.cartesian_prod(*(torch.arange(n) for n in raw.shape)).tolist():
        d, ds = float(raw[tuple(idx)]), float(syn[tuple(idx)])
        out[tuple(idx)] = ds if d == 0 else d
    return out


def test_supplement_depth_fill_holes_matches_naive_loop():
    """Shows consistency with our reading of the released ``np.where(raw == 0, syn, raw)``."""
    g = torch.Generator().manual_seed(2)
    raw = torch.rand(2, 5, 6, generator=g) * 3
    syn = torch.rand(2, 5, 6, generator=g) * 3
    raw[torch.rand(raw.shape, generator=g) < 0.3] = 0
    syn[torch.rand(syn.shape, generator=g) < 0.3] = 0
    out = supplement_depth(raw, syn, rule="fill_holes")
    assert torch.equal(out, _naive_fill_holes(raw, syn))
    assert bool((out[(syn == 0) & (raw > 0)] > 0).all())


def test_depth_stage_rule():
    points, _, K, poses, s = _small_scene(2)
    raw = torch.full((2, 18, 24), 1.5)
    raw[0, :4] = 0
    frames = [_frame(raw[b], K, poses[b], b) for b in range(2)]
    syn = DepthStage("synthetic", spacing=s)(points, frames)
    for rule in ("paper", "fill_holes"):
        got = DepthStage("supplemented", spacing=s, rule=rule)(points, frames)
        assert torch.equal(got, supplement_depth(raw, syn, rule=rule))
    assert bool(((syn == 0) & (raw > 0)).any())  # the rules differ on this scene
    with pytest.raises(InputError, match=r"depth\.rule"):
        DepthStage(rule="nearest")


def test_depth_stage_is_its_synthetic_depth_then_its_mode():
    """The seams a cache wraps: ``stage(P, frames) == from_synthetic(frames, synthetic(P, ...))``,
    and ``cache_key()`` names the render settings but not the rule applied after them."""
    scene = make_synthetic_scene("tiny", seed=0, frames=2)
    frames = list(scene.frames)
    keys = []
    for mode, rule in (
        ("synthetic", "paper"),
        ("supplemented", "paper"),
        ("supplemented", "fill_holes"),
    ):
        stage = DepthStage(mode, rule=rule)
        stage.prepare(scene)
        split = stage.from_synthetic(frames, stage.synthetic(scene.points, frames))
        assert torch.equal(stage(scene.points, frames), split)
        keys.append(stage.cache_key())
    assert keys[0] == keys[1] == keys[2]
    other = DepthStage("synthetic", splat_scale=1.5)
    other.prepare(scene)
    assert other.cache_key() != keys[0]


def test_estimate_point_spacing_mesh_and_cloud():
    from ovmap.synthetic.primitives import grid_rect

    mesh = grid_rect((0, 0, 0), (1.2, 0, 0), (0, 0.9, 0), 0.03)
    pts = torch.from_numpy(mesh.vertices).float()
    faces = torch.from_numpy(mesh.faces)
    assert estimate_point_spacing(pts, faces) == pytest.approx(0.03, rel=1e-4)
    assert estimate_point_spacing(pts) == pytest.approx(0.03, rel=1e-4)
    doubled = torch.cat([pts, pts])  # coincident copies (unshared vertices) are skipped
    assert estimate_point_spacing(doubled, sample=500) == pytest.approx(0.03, rel=1e-4)
    with pytest.raises(InputError, match="at least 2"):
        estimate_point_spacing(pts[:1])
    with pytest.raises(InputError, match="coincide"):
        estimate_point_spacing(torch.zeros(5, 3))


def test_render_synthetic_depth_checks_arguments():
    points, _, K, poses, _ = _small_scene(0)
    with pytest.raises(InputError, match="spacing"):
        render_synthetic_depth(points, K, poses, (8, 8), 0.0)
    with pytest.raises(InputError, match="splat_scale"):
        render_synthetic_depth(points, K, poses, (8, 8), 0.05, splat_scale=0)


def _frame(depth, K, pose, index=0):
    h, w = depth.shape
    return Frame(torch.zeros(h, w, 3, dtype=torch.uint8), depth, K, pose, index)


def test_depth_stage_modes():
    points, _, K, poses, s = _small_scene(2)
    raw = torch.full((2, 18, 24), 1.5)
    raw[0, :4] = 0  # a band of holes
    frames = [_frame(raw[b], K, poses[b], b) for b in range(2)]
    assert torch.equal(DepthStage("raw")(points, frames), raw)
    syn = DepthStage("synthetic", spacing=s)(points, frames)
    assert torch.equal(syn, render_synthetic_depth(points, K, poses, (18, 24), s))
    sup = DepthStage("supplemented", spacing=s)(points, frames)
    assert torch.equal(sup, supplement_depth(raw, syn))
    # no spacing given and no prepare(): estimated from the bare cloud on the first call
    lazy = DepthStage("synthetic")
    lazy(points, frames)
    assert lazy._spacing == pytest.approx(estimate_point_spacing(points))
    # a frame without any valid depth is fine here (the pipeline skips it)
    empty = [_frame(torch.zeros(18, 24), K, poses[0])]
    assert float(DepthStage("raw")(points, empty).abs().sum()) == 0.0
    filled = DepthStage("supplemented", spacing=s)(points, empty)  # eq. 1: all from I_d'
    assert torch.equal(filled, DepthStage("synthetic", spacing=s)(points, empty))


def test_depth_stage_errors():
    with pytest.raises(InputError, match="raw, synthetic, supplemented"):
        DepthStage("mixed")
    with pytest.raises(InputError, match="spacing"):
        DepthStage(spacing=-1.0)
    K = torch.eye(3)
    frames = [_frame(torch.ones(4, 4), K, torch.eye(4)), _frame(torch.ones(4, 5), K, torch.eye(4))]
    with pytest.raises(InputError, match="share the depth size"):
        DepthStage("raw")(torch.zeros(1, 3), frames)
    with pytest.raises(InputError, match="at least one frame"):
        DepthStage("raw")(torch.zeros(1, 3), [])


@pytest.mark.slow
def test_tiny_scene_synthetic_and_supplemented_depth():
    scene = make_synthetic_scene("tiny", seed=0, frames=10)
    stage = DepthStage("synthetic")
    stage.prepare(scene)
    assert stage._spacing == pytest.approx(scene.meta["params"]["spacing"], rel=0.05)
    assert stage._normals is not None
    frames = [scene.frames[i] for i in range(10)]  # with sensor artefacts
    clean = torch.stack([scene.frames.render(i, artefacts=False).depth for i in range(10)])
    reflective = torch.stack([scene.frames.render_layers(i).reflective for i in range(10)])
    raw = torch.stack([f.depth for f in frames])
    syn = stage(scene.points, frames)
    both = (syn > 0) & (clean > 0)
    assert float(both.float().mean()) > 0.95
    close = ((syn - clean).abs() < 0.03)[both]
    assert float(close.float().mean()) >= 0.95
    # supplemented depth: far fewer holes than the raw depth, reflective holes filled correctly
    sup = DepthStage("supplemented")
    sup.prepare(scene)
    filled = sup(scene.points, frames)
    holes_raw = float(((raw == 0) & (clean > 0)).float().mean())
    holes_sup = float(((filled == 0) & (clean > 0)).float().mean())
    assert holes_raw > 0.05 and holes_sup < 0.1 * holes_raw
    glass = reflective & (raw == 0) & (clean > 0)
    assert int(glass.sum()) > 100
    assert float(((filled - clean).abs() < 0.03)[glass].float().mean()) > 0.9
    # where raw depth is valid and the cloud has a point, raw depth is kept untouched
    keep = (raw > 0) & (syn > 0)
    assert torch.equal(filled[keep], raw[keep])


def test_stage_normals_follow_the_mesh():
    scene = make_synthetic_scene("tiny", seed=1, frames=2)
    stage = DepthStage("synthetic", use_normals=False)
    stage.prepare(scene)
    assert stage._normals is None
    stage = DepthStage("synthetic")
    stage.prepare(scene)
    assert torch.allclose(stage._normals, vertex_normals(scene.points, scene.faces))
    frames = [scene.frames[0]]
    first = stage(scene.points, frames)
    again = stage(scene.points.clone(), frames)  # the same cloud, e.g. moved to a device
    assert stage._normals is not None and torch.equal(first, again)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_synthetic_depth_on_cuda_matches_cpu():
    points, normals, K, poses, s = _small_scene(4)
    cpu = render_synthetic_depth(points, K, poses, (18, 24), s, normals=normals)
    gpu = render_synthetic_depth(
        points.cuda(), K.cuda(), poses.cuda(), (18, 24), s, normals=normals.cuda()
    )
    assert gpu.device.type == "cuda"
    assert torch.allclose(gpu.cpu(), cpu, atol=1e-5, rtol=0)
