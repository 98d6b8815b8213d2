"""Felzenszwalb mesh superpoints against a literal transcription of ScanNet's segmentator.cpp."""

import math

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.superpoints import (
    relabel_segments,
    segment_mesh,
    segmentator_edges,
    segmentator_vertex_normals,
)

# --------------------------------------------------------------------------- naive reference


class _Universe:
    """The reference disjoint-set forest (union by rank, find points x at its root)."""

    def __init__(self, n):
        self.p, self.rank, self.size = list(range(n)), [0] * n, [1] * n

    def find(self, x):
        y = x
        while y != self.p[y]:
            y = self.p[y]
        self.p[x] = y
        return y

    def join(self, x, y):
        if self.rank[x] > self.rank[y]:
            self.p[y] = x
            self.size[x] += self.size[y]
        else:
            self.p[x] = y
            self.size[y] += self.size[x]
            if self.rank[x] == self.rank[y]:
                self.rank[y] += 1


def _naive_segment(points, faces, k_thresh, seg_min_verts, real=float):
    """segmentator.cpp line by line, with scalars of type ``real`` (float or np.float32)."""
    pts = [[real(c) for c in p] for p in points.tolist()]
    n = len(pts)
    normals = [[real(0), real(0), real(0)] for _ in range(n)]
    counts = [0] * n
    edges = []
    one = real(1)
    for f in faces.tolist():
        i1, i2, i3 = f
        p1, p2, p3 = pts[i1], pts[i2], pts[i3]
        edges += [(i1, i2), (i1, i3), (i3, i2)]
        u = [p2[j] - p1[j] for j in range(3)]
        v = [p3[j] - p1[j] for j in range(3)]
        c = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
        length = real(math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]))
        normal = [x / length for x in c]
        for i in (i1, i2, i3):  # lerp(normals[i], normal, 1 / (counts[i] + 1))
            t = one / (real(counts[i]) + one)
            s = one - t
            normals[i] = [t * normal[j] + s * normals[i][j] for j in range(3)]
            counts[i] += 1
    weighted = []
    for a, b in edges:
        d = [pts[b][j] - pts[a][j] for j in range(3)]
        dd = real(math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
        d = [x / dd for x in d]
        n1, n2 = normals[a], normals[b]
        dot = n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2]
        dot2 = n2[0] * d[0] + n2[1] * d[1] + n2[2] * d[2]
        w = one - dot
        if dot2 > 0:
            w = w * w
        weighted.append((w, a, b))
    weighted = sorted(weighted, key=lambda e: e[0])  # stable: ties keep face order
    u = _Universe(n)
    k = real(k_thresh)
    threshold = [k] * n
    for w, a, b in weighted:
        a, b = u.find(a), u.find(b)
        if a != b and w <= threshold[a] and w <= threshold[b]:
            u.join(a, b)
            a = u.find(a)
            threshold[a] = w + k / real(u.size[a])
    for _, a, b in weighted:
        a, b = u.find(a), u.find(b)
        if a != b and (u.size[a] < seg_min_verts or u.size[b] < seg_min_verts):
            u.join(a, b)
    return [u.find(q) for q in range(n)]


# --------------------------------------------------------------------------- meshes


def _grid(nx, ny, height=None):
    """An (nx × ny)-vertex height field z = height(x, y) over [0, 1]², two triangles per cell."""
    x, y = torch.meshgrid(torch.linspace(0, 1, nx), torch.linspace(0, 1, ny), indexing="ij")
    z = torch.zeros_like(x) if height is None else height(x, y)
    points = torch.stack([x, y, z], -1).reshape(-1, 3).double()
    i = torch.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)]).reshape(-1, 3)
    return points, faces


def _box(n):
    """The closed surface of the unit cube, n × n vertices per side, outward normals."""
    points, faces = [], []
    for axis in range(3):
        for side in (0.0, 1.0):
            p, f = _grid(n, n)
            q = torch.empty_like(p)
            q[:, axis] = side
            q[:, (axis + 1) % 3], q[:, (axis + 2) % 3] = p[:, 0], p[:, 1]
            if side == 0.0:
                f = f[:, [0, 2, 1]]
            faces.append(f + sum(x.shape[0] for x in points))
            points.append(q)
    points, faces = torch.cat(points), torch.cat(faces)
    merged, inverse = torch.unique(torch.round(points * 1e6), dim=0, return_inverse=True)
    return merged / 1e6, inverse[faces]


def _shuffled(points, faces, seed, noise):
    g = torch.Generator().manual_seed(seed)
    points = points + noise * torch.randn(points.shape, generator=g, dtype=points.dtype)
    perm = torch.randperm(points.shape[0], generator=g)
    new_id = torch.empty_like(perm)
    new_id[perm] = torch.arange(perm.shape[0])
    faces = new_id[faces][torch.randperm(faces.shape[0], generator=g)]
    return points[perm], faces


def _meshes():
    wavy = _grid(14, 16, lambda x, y: 0.15 * torch.sin(6 * x) * torch.cos(5 * y))
    bumps = _grid(15, 15, lambda x, y: 0.3 * ((x - 0.5) ** 2 + (y - 0.3).abs()))
    return {
        "wavy": _shuffled(*wavy, seed=0, noise=0.003),
        "bumps": _shuffled(*bumps, seed=1, noise=0.01),
        "box": _shuffled(*_box(8), seed=2, noise=0.004),
    }


MESHES = _meshes()


def _same_partition(x, y):
    pairs = {(int(a), int(b)) for a, b in zip(x, y)}
    return len(pairs) == len(set(x)) == len(set(y))


# --------------------------------------------------------------------------- against the reference


@pytest.mark.parametrize("name", sorted(MESHES))
@pytest.mark.parametrize("k_thresh", [0.002, 0.02, 0.05, 0.5])
@pytest.mark.parametrize("seg_min_verts", [1, 6, 20])
def test_segment_mesh_matches_naive_float64(name, k_thresh, seg_min_verts):
    points, faces = MESHES[name]
    expected = _naive_segment(points, faces, k_thresh, seg_min_verts)
    got = segment_mesh(points, faces, k_thresh, seg_min_verts)
    assert got.dtype == torch.int64 and got.shape == (points.shape[0],)
    assert got.tolist() == expected  # the root ids, hence also the partition


@pytest.mark.parametrize("name", sorted(MESHES))
@pytest.mark.parametrize("k_thresh", [0.01, 0.05])
def test_segment_mesh_matches_naive_float32(name, k_thresh):
    # float32 like the C++ tool: every weight and threshold rounds as the tool's floats do.
    points, faces = MESHES[name]
    points = points.float()
    expected = _naive_segment(points, faces, k_thresh, 20, real=np.float32)
    assert segment_mesh(points, faces, k_thresh, 20).tolist() == expected


def test_segment_mesh_sanity_across_parameters():
    points, faces = MESHES["wavy"]
    counts = [len(set(segment_mesh(points, faces, k, 1).tolist())) for k in (0.001, 0.01, 0.1, 10)]
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1] == 1
    seg = segment_mesh(points, faces, 0.001, 20)
    assert (torch.unique(seg, return_counts=True)[1] >= 20).all()
    partition = segment_mesh(points, faces, 0.001, 20, relabel=True)
    assert _same_partition(partition.tolist(), seg.tolist())
    assert partition.max() + 1 == len(set(seg.tolist())) and partition[0] == 0


# --------------------------------------------------------------------------- hand cases


def _roof(flip=False):
    """Two faces meeting at a 90° ridge along y (z = 1); normals up-and-out, or flipped."""
    points = torch.tensor([[-1.0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 1, 1]])
    faces = torch.tensor([[0, 2, 3], [1, 3, 2]])  # edge 0 is (eave 0 → ridge 2)
    return points, faces[:, [0, 2, 1]] if flip else faces


def test_vertex_normals_are_unnormalised_means():
    points, faces = _roof()
    n = segmentator_vertex_normals(points, faces)
    h = 1 / math.sqrt(2)
    torch.testing.assert_close(n[0], torch.tensor([-h, 0, h]))
    torch.testing.assert_close(n[2], torch.tensor([0.0, 0, h]))  # mean of two faces: |n| < 1
    assert float(n[2].norm()) < 0.75
    lonely = segmentator_vertex_normals(torch.cat([points, torch.ones(1, 3)]), faces)
    assert lonely[4].tolist() == [0.0, 0.0, 0.0]


def test_edges_follow_the_tool_order_and_square_convex_weights():
    points, faces = _roof()
    e = segmentator_edges(points, faces)
    assert e.a.tolist() == [0, 0, 3, 1, 1, 2] and e.b.tolist() == [2, 3, 2, 3, 2, 3]
    # eave → ridge: 1 - n_a·n_b = 1 - 1/2; n_b points along the edge (convex) → squared.
    assert float(e.weight[0]) == pytest.approx(0.25)
    assert float(e.weight[2]) == pytest.approx(0.5)  # along the ridge: n_b ⟂ edge, not squared
    flipped = segmentator_edges(*_roof(flip=True))  # the same fold seen as a valley: concave
    assert flipped.a[1] == 0 and flipped.b[1] == 2
    assert float(flipped.weight[1]) == pytest.approx(0.5)


@pytest.mark.parametrize("convex", [True, False])
def test_fold_between_perpendicular_planes_separates_them(convex):
    n = 12
    floor, f_floor = _grid(n, n)  # z = 0, normals +z
    wall, f_wall = _grid(n, n)  # x = 0 (shares the line x = 0, z = 0 with the floor)
    wall = torch.stack([torch.zeros(n * n, dtype=wall.dtype), wall[:, 1], wall[:, 0]], 1)
    f_wall = f_wall[:, [0, 2, 1]]  # normals +x: with the floor a concave (room) corner
    points = torch.cat([floor, wall])
    faces = torch.cat([f_floor, f_wall + n * n])
    points, inverse = torch.unique(points, dim=0, return_inverse=True)
    faces = inverse[faces]
    if convex:  # flip both: normals -z and -x, the outside of a box edge
        faces = faces[:, [0, 2, 1]]
    seg = segment_mesh(points, faces, k_thresh=0.05, seg_min_verts=20)
    on_floor = (points[:, 2] == 0) & (points[:, 0] > 0)
    on_wall = (points[:, 0] == 0) & (points[:, 2] > 0)
    assert len(set(seg.tolist())) == 2
    assert len(set(seg[on_floor].tolist())) == 1 and len(set(seg[on_wall].tolist())) == 1
    assert seg[on_floor][0] != seg[on_wall][0]
    assert len(set(segment_mesh(points, faces, k_thresh=100.0).tolist())) == 1


def test_flat_grid_is_one_segment():
    points, faces = _grid(20, 17)
    for seg_min_verts in (1, 20):
        seg = segment_mesh(points.float(), faces, 0.05, seg_min_verts)
        assert len(set(seg.tolist())) == 1
        root = int(seg[0])
        assert seg[root] == root  # ids are root vertex indices


def test_small_patch_is_merged_by_the_min_size_pass():
    points, faces = _grid(12, 12)
    spike = 5 * 12 + 6
    points[spike, 2] = 0.5  # one steep spike: its few vertices differ sharply from the plane
    alone = segment_mesh(points, faces, 0.05, 1)
    assert len(set(alone.tolist())) > 1
    sizes = torch.unique(alone, return_counts=True)[1]
    assert int(sizes.min()) < 20 and int(sizes.max()) > 100
    merged = segment_mesh(points, faces, 0.05, 20)
    assert len(set(merged.tolist())) == 1


def test_unused_vertices_stay_alone_and_ids_follow_the_device():
    points, faces = _grid(6, 6)
    points = torch.cat([points, torch.tensor([[5.0, 5, 5]], dtype=points.dtype)])
    seg = segment_mesh(points, faces, 0.05, 20)
    assert seg[-1] == points.shape[0] - 1 and (seg[:-1] != seg[-1]).all()
    assert seg.device == points.device
    assert segment_mesh(points, faces.int(), 0.05, 20).tolist() == seg.tolist()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_segment_mesh_on_cuda_matches_cpu():
    points, faces = MESHES["box"]
    seg = segment_mesh(points.cuda(), faces.cuda(), 0.05, 20)
    assert seg.device.type == "cuda" and seg.cpu().tolist() == segment_mesh(points, faces).tolist()


def test_degenerate_faces_and_repeated_points_are_harmless():
    points, faces = _grid(8, 8)
    bad = torch.tensor([[0, 1, 1], [2, 2, 2]])  # zero-area faces: no normal, edges kept
    seg = segment_mesh(points, torch.cat([faces, bad]), 0.05, 1)
    assert len(set(seg.tolist())) == 1
    n = segmentator_vertex_normals(points, torch.cat([faces, bad]))
    assert torch.isfinite(n).all()
    torch.testing.assert_close(n, segmentator_vertex_normals(points, faces))


def test_relabel_segments_first_appearance():
    assert relabel_segments(torch.tensor([4, 4, 1, 9, 1, 4])).tolist() == [0, 0, 1, 2, 1, 0]
    assert relabel_segments(torch.zeros(0, dtype=torch.int64)).tolist() == []


# --------------------------------------------------------------------------- errors


def test_input_errors():
    points, faces = _grid(4, 4)
    with pytest.raises(InputError, match="needs a mesh with faces; this scene has a bare cloud"):
        segment_mesh(points, None)
    with pytest.raises(InputError, match="needs a mesh with faces"):
        segment_mesh(points, torch.zeros(0, 3, dtype=torch.int64))
    with pytest.raises(InputError, match=r"outside 0\.\.15"):
        segment_mesh(points, faces + 1)
    with pytest.raises(InputError, match=r"outside"):
        segment_mesh(points, faces - 1)
    nan = points.clone()
    nan[3, 1] = float("nan")
    with pytest.raises(InputError, match="finite; 1 of 16"):
        segment_mesh(nan, faces)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        segment_mesh(points[:, :2], faces)
    with pytest.raises(InputError, match=r"\(F, 3\)"):
        segment_mesh(points, faces[:, :2])
    with pytest.raises(InputError, match="integer"):
        segment_mesh(points, faces.float())
    with pytest.raises(InputError, match="float32 or float64"):
        segment_mesh(points.half(), faces)
    with pytest.raises(InputError, match="k_thresh"):
        segment_mesh(points, faces, k_thresh=-0.1)
    with pytest.raises(InputError, match="seg_min_verts"):
        segment_mesh(points, faces, seg_min_verts=2.5)


# --------------------------------------------------------------------------- the stage
# (kept here with the op: the brief's file list has no tests/stages/ module)


def _scene(points, faces, superpoints=None):
    from ovmap.data.types import ListFrameSource, Scene

    colors = torch.zeros(points.shape[0], 3, dtype=torch.uint8)
    return Scene("s", points.float(), colors, faces, ListFrameSource([]), superpoints=superpoints)


def test_stage_felzenszwalb_gives_contiguous_ids_of_segment_mesh():
    from ovmap.stages.superpoints import SuperpointStage

    points, faces = MESHES["bumps"]
    scene = _scene(points, faces)
    ids = SuperpointStage("felzenszwalb", k_thresh=0.02, seg_min_verts=6)(scene)
    roots = segment_mesh(scene.points, faces, 0.02, 6)
    assert ids.dtype == torch.int64 and ids.tolist() == relabel_segments(roots).tolist()
    assert sorted(set(ids.tolist())) == list(range(int(ids.max()) + 1))


def test_stage_precomputed_and_none():
    from ovmap.stages.superpoints import SuperpointStage

    points, faces = _grid(3, 3)
    scene = _scene(points, None, superpoints=torch.tensor([8, 8, 3, 3, 8, 0, 0, 0, 3]))
    assert SuperpointStage("precomputed")(scene).tolist() == [0, 0, 1, 1, 0, 2, 2, 2, 1]
    assert SuperpointStage("none")(scene).tolist() == list(range(9))
    with pytest.raises(InputError, match=r"superpoints=precomputed needs the scene's segs\.json"):
        SuperpointStage("precomputed")(_scene(points, faces))
    with pytest.raises(InputError, match="superpoints=felzenszwalb needs a mesh with faces"):
        SuperpointStage()(scene)


def test_stage_rejects_bad_settings():
    from ovmap.stages.superpoints import SuperpointStage

    with pytest.raises(
        InputError, match="felzenszwalb, felzenszwalb_cloud, precomputed, none; got 'slic'"
    ):
        SuperpointStage("slic")
    with pytest.raises(InputError, match="knn"):
        SuperpointStage("felzenszwalb_cloud", knn=1)
    with pytest.raises(InputError, match="k_thresh"):
        SuperpointStage(k_thresh=float("nan"))
    with pytest.raises(InputError, match="seg_min_verts"):
        SuperpointStage(seg_min_verts=-1)
    assert "k_thresh=0.05" in repr(SuperpointStage())


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_numba_face_normals_and_edge_weights_are_bit_identical(dtype):
    """The one-pass numba kernels segment_mesh runs against the op-for-op numpy versions (the
    Segmentator's float order), on a synthetic room: bit for bit (consistency)."""
    from ovmap.ops.superpoints import (
        _edges_np,
        _edges_numba,
        _face_unit_normals,
        _face_unit_normals_numba,
        _running_mean_normals,
    )
    from ovmap.synthetic import make_synthetic_scene

    scene = make_synthetic_scene("tiny", seed=4)
    p = np.ascontiguousarray(scene.points.numpy().astype(dtype))
    f = np.ascontiguousarray(scene.faces.numpy())
    f[0] = [f[0, 0], f[0, 0], f[0, 1]]  # a degenerate face: NaN normal, skipped
    face_n = _face_unit_normals(p, f)
    assert np.array_equal(face_n, _face_unit_normals_numba(p, f), equal_nan=True)
    normals = _running_mean_normals(p.shape[0], f, face_n)
    for x, y in zip(_edges_np(p, f, normals), _edges_numba(p, f, normals), strict=True):
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)


def test_cloud_superpoints_follow_the_objects_of_a_room():
    """``segment_cloud`` on the synthetic room's bare cloud: segments rarely straddle two GT
    instances (purity), there are far fewer of them than points, and it is deterministic."""
    from ovmap.ops.superpoints import segment_cloud
    from ovmap.synthetic import make_synthetic_scene

    scene = make_synthetic_scene("tiny", seed=0)
    seg = segment_cloud(scene.points, knn=16, k_thresh=0.05, seg_min_verts=20)
    gt = scene.gt.instance_ids
    assert seg.shape == gt.shape and int(seg.min()) == 0
    num = int(seg.max()) + 1
    assert 20 < num < scene.num_points // 20
    pair, count = torch.unique(seg * (int(gt.max()) + 1) + gt, return_counts=True)
    majority = torch.zeros(num, dtype=torch.int64).scatter_reduce_(
        0, pair // (int(gt.max()) + 1), count, reduce="amax"
    )
    assert float(majority.sum()) / scene.num_points > 0.9  # points in their segment's majority
    assert torch.equal(seg, segment_cloud(scene.points, knn=16, k_thresh=0.05, seg_min_verts=20))
    with pytest.raises(InputError, match="knn"):
        segment_cloud(scene.points, knn=1)


def test_cloud_superpoints_stage_and_pipeline_on_a_bare_cloud():
    """``superpoints=felzenszwalb_cloud`` maps a scene without faces (where ``felzenszwalb``
    refuses) far better than no superpoints. (On this scene it stays below the mesh's: AP50
    0.44 against 0.61; ``superpoints=none`` gives 0.13.)"""
    import dataclasses

    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from eval import evaluate, get_benchmark
    from ovmap.config import CONF_DIR, register_configs
    from ovmap.job import eval_scene_of
    from ovmap.synthetic import make_synthetic_scene

    register_configs()
    scene = make_synthetic_scene("tiny", seed=0)
    bare = dataclasses.replace(scene, faces=None)
    aps = {}
    for name, method in (("none", "none"), ("cloud", "felzenszwalb_cloud")):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            # the framework pipeline (ovmap_plus at the paper's old OR 0.3): no kNN-80 smoothing
            # to stand in for superpoints
            overrides = ["experiment=ovmap_plus", "merge.threshold=0.3"]
            cfg = compose("config", [*overrides, f"superpoints={method}"])
        imap = instantiate(cfg.pipeline).run(bare, instantiate(cfg.segmenter))
        res = evaluate(
            [eval_scene_of(imap, bare.gt.instance_ids, True)], get_benchmark("class_agnostic")
        )
        aps[name] = res.summary()["ap50"]
    assert aps["cloud"] > 0.35 and aps["cloud"] > aps["none"] + 0.2, aps
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["experiment=ovmap_paper"])
    with pytest.raises(InputError, match="felzenszwalb_cloud"):
        instantiate(cfg.superpoints)(bare)


def test_segment_cloud_with_view_dirs_joins_convex_folds_before_concave_ones():
    """A fold seen from its convex side (a roof ridge from above) joins into fewer segments than
    the same fold seen from the concave side (a valley): the Segmentator's convexity rule on
    normals oriented by ``view_dirs``; without them there is no side to tell."""
    from ovmap.ops.superpoints import segment_cloud

    g = torch.stack(torch.meshgrid(torch.arange(30.0), torch.arange(20.0), indexing="ij"), -1)
    x, y = (g.reshape(-1, 2) * 0.02).unbind(1)
    pts = torch.stack([x, y, -(x - 0.29).abs() * float(np.tan(np.radians(45)))], 1)  # 90° fold
    up = torch.tensor([[0.0, 0.0, 1.0]]).expand_as(pts)
    ridge = segment_cloud(pts, 8, 0.01, 20, view_dirs=up).unique().numel()
    valley = segment_cloud(pts, 8, 0.01, 20, view_dirs=-up).unique().numel()
    unoriented = segment_cloud(pts, 8, 0.01, 20).unique().numel()
    assert ridge == 2 and valley > 2 and unoriented > 2  # measured: 2, 4, 4
    with pytest.raises(InputError, match="view_dirs must be"):
        segment_cloud(pts, 8, view_dirs=up[:5])


def test_segment_cloud_color_weight_cuts_a_flat_surface_where_its_colour_changes():
    from ovmap.ops.superpoints import segment_cloud
    from ovmap.stages.superpoints import SuperpointStage

    g = torch.stack(torch.meshgrid(torch.arange(20.0), torch.arange(20.0), indexing="ij"), -1)
    pts = torch.cat([g.reshape(-1, 2) * 0.02, torch.zeros(400, 1)], 1)  # one plane
    colors = torch.full((400, 3), 200, dtype=torch.uint8)
    colors[pts[:, 0] >= 0.2] = torch.tensor([30, 60, 200], dtype=torch.uint8)  # half blue
    plain = segment_cloud(pts, 8, 0.05, 20)
    cut = segment_cloud(pts, 8, 0.05, 20, colors=colors, color_weight=0.5)
    assert plain.unique().numel() == 1 and cut.unique().numel() == 2
    left = pts[:, 0] < 0.2
    assert cut[left].unique().numel() == 1 and cut[~left].unique().numel() == 1
    with pytest.raises(InputError, match="needs"):
        segment_cloud(pts, 8, color_weight=0.5)
    with pytest.raises(InputError, match="color_weight"):
        SuperpointStage("felzenszwalb_cloud", color_weight=-1.0)


# --------------------------------------------------------------------------- tie order


def _terraced_grid(n, heights):
    """An n × n grid of 2 cm cells whose vertices stand at height 0 or 2 cm (``heights``, one
    digit per vertex): float32 like the tool's, many exactly equal edge weights."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    z = np.array([int(c) for c in heights])
    points = np.stack([i.reshape(-1), j.reshape(-1), z], 1).astype(np.float32) * np.float32(0.02)
    c = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).reshape(-1)  # cell corners
    faces = np.concatenate([np.stack([c, c + n, c + 1], 1), np.stack([c + 1, c + n, c + n + 1], 1)])
    return torch.from_numpy(points), torch.from_numpy(faces)


# segIndices of ScanNet's Segmentator (segmentator.cpp at ScanNet/ScanNet 3830fce, built with
# g++ 12.2.0 at -O0 as its Makefile does, and at -O2: the same) on these meshes written as
# binary PLY, kThresh 0.05: (n, heights, segMinVerts) → the tool's segIndices.
SEGMENTATOR_OUTPUT = {
    (6, "111111100001100101001000101001111111", 2): (
        "1 1 3 3 3 17 12 12 3 9 9 17 12 12 20 20 22 17 24 20 20 32 22 22 24 32 32 32 34 34 24 32 "
        "32 34 34 34"
    ),
    (8, "1001001111001000001010100000111000010101011010101000001011000100", 3): (
        "2 2 2 2 25 25 25 25 2 2 25 25 25 25 22 22 25 25 25 25 25 22 22 30 25 25 25 25 25 22 30 "
        "30 25 25 25 25 57 30 57 57 25 25 57 57 57 57 57 55 50 50 50 57 57 57 55 55 50 57 57 57 "
        "57 57 55 55"
    ),
}
TERRACED_8 = next(heights for n, heights, _ in SEGMENTATOR_OUTPUT if n == 8)


@pytest.mark.parametrize("case", sorted(SEGMENTATOR_OUTPUT))
def test_segment_mesh_std_sort_equals_the_segmentator_binary_on_ties(case):
    """Fidelity: the tool's own output (recorded), which the stable tie order misses here."""
    n, heights, seg_min_verts = case
    points, faces = _terraced_grid(n, heights)
    tool = [int(x) for x in SEGMENTATOR_OUTPUT[case].split()]
    ours = segment_mesh(points, faces, 0.05, seg_min_verts, tie_order="std_sort")
    assert ours.tolist() == tool
    stable = segment_mesh(points, faces, 0.05, seg_min_verts)
    assert not _same_partition(stable.tolist(), tool)


def _check_valid_partition(seg, faces, seg_min_verts):
    """Each segment is named by a vertex of its own, is connected and has seg_min_verts or more
    vertices (the mesh is connected)."""
    seg = seg.tolist()
    assert all(seg[r] == r for r in set(seg))
    neighbours = {v: set() for v in range(len(seg))}
    for a, b, c in faces.tolist():
        for u, v in ((a, b), (a, c), (b, c)):
            neighbours[u].add(v)
            neighbours[v].add(u)
    for root in set(seg):
        members = {v for v, s in enumerate(seg) if s == root}
        reached, todo = {root}, [root]
        while todo:
            for v in neighbours[todo.pop()] & members - reached:
                reached.add(v)
                todo.append(v)
        assert reached == members and len(members) >= seg_min_verts


def test_segment_mesh_tie_orders_give_different_valid_partitions():
    points, faces = _terraced_grid(8, TERRACED_8)
    stable = segment_mesh(points, faces, 0.05, 3)
    std_sort = segment_mesh(points, faces, 0.05, 3, tie_order="std_sort")
    assert not _same_partition(stable.tolist(), std_sort.tolist())
    for seg in (stable, std_sort):
        _check_valid_partition(seg, faces, 3)
    with pytest.raises(InputError, match="tie_order must be one of stable, std_sort; got 'sorted'"):
        segment_mesh(points, faces, tie_order="sorted")


def test_stage_and_config_tie_order():
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, build, register_configs
    from ovmap.stages.superpoints import SuperpointStage

    points, faces = _terraced_grid(8, TERRACED_8)
    scene = _scene(points, faces)
    ids = SuperpointStage(seg_min_verts=3, tie_order="std_sort")(scene)
    roots = segment_mesh(points, faces, 0.05, 3, tie_order="std_sort")
    assert ids.tolist() == relabel_segments(roots).tolist()
    assert "tie_order='stable'" in repr(SuperpointStage())
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        default = compose("config", [])
        paper = compose("config", ["experiment=ovmap_paper"])
        bogus = compose("config", ["experiment=ovmap_paper", "superpoints.tie_order=bogus"])
    assert default.superpoints.tie_order == "stable"
    assert paper.superpoints.tie_order == "std_sort"  # the release runs the C++ binary
    assert build(default.superpoints, "superpoints").tie_order == "stable"
    with pytest.raises(
        InputError, match=r"superpoints\.tie_order must be one of stable, std_sort; got 'bogus'"
    ):
        build(bogus.superpoints, "superpoints")
