"""SAM3D's merge (ovmap.ops.sam3d): hand-made clouds with known answers, and a naive-loop oracle.

The oracle below is written from our reading of the released SAM3D code (the brief in the
module docs of ``ovmap.ops.sam3d``). Agreement with it shows the batched ops are consistent with
that reading — not that they are faithful to the release; fidelity is measured against the
released code itself by a separate script (outside the project).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.sam3d import (
    CloudTreeMerger,
    LabelledCloud,
    Matches,
    ensemble_superpoints,
    frame_clouds,
    match_points,
    merge_cloud_pair,
    nearest_neighbors,
    relabel_by_overlap,
    remove_small_groups,
    renumber_groups,
    transfer_labels,
    voxel_hash,
    voxelize,
)
from ovmap.stages.sam3d import SAM3DMergeStage
from ovmap.testing import fake_cuda
from tests.ops.tree_oracle import merge_cloud_tree

V = 0.05  # SAM3D's voxel


# ----------------------------------------------------------------------------- naive oracle


def _naive_hash(cell) -> int:
    h = 14695981039346656037
    for c in cell:
        h = (h * 1099511628211) % 2**64
        h ^= int(c)
    return h


def _naive_voxelize(coord: list, voxel: float) -> list[int]:
    """Indices kept: the lowest-index point of each voxel, voxels by ascending unsigned hash."""
    cells = [tuple(math.floor(c / voxel) for c in p) for p in coord]
    if not cells:
        return []
    low = [min(c[d] for c in cells) for d in range(3)]
    first: dict[int, int] = {}
    for i, c in enumerate(cells):
        h = _naive_hash([c[d] - low[d] for d in range(3)])
        first.setdefault(h, i)
    return [first[h] for h in sorted(first)]


def _naive_remove_small(group: list, th: int) -> list:
    count: dict[int, int] = {}
    for g in group:
        count[g] = count.get(g, 0) + 1
    return [g if g < 0 or count[g] >= th else -1 for g in group]


def _naive_renumber(group: list) -> list:
    ids = sorted({g for g in group if g >= 0})
    rank = {g: i for i, g in enumerate(ids)}
    return [rank[g] if g >= 0 else -1 for g in group]


def _naive_matches(src: list, ref: list, radius: float) -> list[tuple[int, int]]:
    out = []
    for i, p in enumerate(src):
        best, best_d = -1, math.inf
        for j, q in enumerate(ref):
            d = math.dist(p, q)
            if d < best_d:
                best, best_d = j, d
        if best >= 0 and best_d < radius:
            out.append((i, best))
    return out


def _naive_relabel(ref: list, src: list, pairs: list, ratio: float) -> list:
    """One direction of the merge, as a loop over matched pairs with dicts."""
    shift = max(ref) + 1 if ref else 0
    new = [g + shift if g >= 0 else -1 for g in src]
    ref_count: dict[int, int] = {}
    for g in ref:
        ref_count[g] = ref_count.get(g, 0) + 1
    src_count: dict[int, int] = {}
    for g in new:
        src_count[g] = src_count.get(g, 0) + 1
    votes: dict[int, dict[int, int]] = {}  # insertion order = first vote in source order
    for i, j in pairs:
        a, b = new[i], ref[j]
        if a < 0:
            new[i] = b
            continue
        if b < 0:
            continue
        votes.setdefault(a, {})
        votes[a][b] = votes[a].get(b, 0) + 1
    for a, per_b in votes.items():
        b, c = max(per_b.items(), key=lambda kv: kv[1])  # first maximum in insertion order
        if c / min(ref_count[b], src_count[a]) >= ratio:
            new = [b if g == a else g for g in new]
    return new


def _naive_pair(c0, c1, voxel=V, radius=1.5, ratio=0.5, th=50):
    (p0, g0), (p1, g1) = c0, c1
    g0, g1 = _naive_remove_small(g0, th), _naive_remove_small(g1, th)
    n1 = _naive_relabel(g0, g1, _naive_matches(p1, p0, radius * voxel), ratio)
    n0 = _naive_relabel(n1, g0, _naive_matches(p0, p1, radius * voxel), ratio)
    coord, group = p0 + p1, _naive_renumber(n0 + n1)
    keep = _naive_voxelize(coord, voxel)
    return [coord[i] for i in keep], [group[i] for i in keep]


def _naive_tree(clouds, **kw):
    nodes = list(clouds)
    while len(nodes) > 1:
        nxt = [_naive_pair(nodes[i], nodes[i + 1], **kw) for i in range(0, len(nodes) - 1, 2)]
        if len(nodes) % 2:
            nxt.append(nodes[-1])
        nodes = nxt
    return nodes[0]


def _naive_transfer(points, cloud, max_distance=0.6):
    coord, group = cloud
    out = []
    for p in points:
        d, j = min((math.dist(p, q), j) for j, q in enumerate(coord))
        out.append(group[j] if d <= max_distance else -1)
    return _naive_renumber(out)


def _naive_ensemble(group, superpoint, th=20, ratio=0.5):
    ref = _naive_renumber(_naive_remove_small(group, th))
    pairs = [(i, i) for i in range(len(group))]
    return _naive_renumber(_naive_relabel(ref, list(superpoint), pairs, ratio))


# ----------------------------------------------------------------------------- helpers


def _t(cloud) -> LabelledCloud:
    coord, group = cloud
    return LabelledCloud(
        torch.tensor(coord, dtype=torch.float64).reshape(-1, 3),
        torch.tensor(group, dtype=torch.int64),
    )


def _l(cloud: LabelledCloud):
    return [tuple(p) for p in cloud.coord.tolist()], cloud.group.tolist()


def _line(lo: int, hi: int, group: int, y: int = 0):
    """Points at the centres of voxels lo..hi-1 along x (row y), all in ``group``."""
    coord = [((i + 0.5) * V, (y + 0.5) * V, 0.5 * V) for i in range(lo, hi)]
    return coord, [group] * (hi - lo)


def _cat(*parts):
    return [p for c, _ in parts for p in c], [g for _, gs in parts for g in gs]


def _labels_at(cloud: LabelledCloud, lo: int, hi: int, y: int = 0) -> set:
    """Ids of the merged cloud's points in voxels lo..hi-1 of row y."""
    cell = torch.floor(cloud.coord / V).long()
    sel = (cell[:, 0] >= lo) & (cell[:, 0] < hi) & (cell[:, 1] == y)
    return set(cloud.group[sel].tolist())


def _random_cloud(g: torch.Generator, n: int, centres: torch.Tensor, p_none: float = 0.2):
    """Random points in a 0.6 m cube, each in the group of its nearest centre, some -1."""
    coord = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.6
    group = torch.cdist(coord, centres).argmin(1)
    group[torch.rand(n, generator=g) < p_none] = -1
    return coord, group


# ----------------------------------------------------------------------------- ids and voxels


def test_voxel_hash_equals_uint64_fnv():
    g = torch.Generator().manual_seed(0)
    cells = torch.randint(0, 2**20, (200, 3), generator=g)
    ours = [v % 2**64 for v in voxel_hash(cells).tolist()]
    assert ours == [_naive_hash(c) for c in cells.tolist()]


@pytest.mark.parametrize("seed", range(4))
def test_voxelize_matches_naive(seed):
    g = torch.Generator().manual_seed(seed)
    coord = torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.4 - 0.2
    assert voxelize(coord, V).tolist() == _naive_voxelize(coord.tolist(), V)


def test_voxelize_per_segment_equals_each_alone():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(50, 3, generator=g, dtype=torch.float64)
    b = torch.rand(70, 3, generator=g, dtype=torch.float64) + 3
    keep = voxelize(torch.cat([a, b]), 0.2, segment=torch.tensor([0] * 50 + [1] * 70))
    expect = voxelize(a, 0.2).tolist() + (voxelize(b, 0.2) + 50).tolist()
    assert keep.tolist() == expect


def test_remove_small_and_renumber_match_naive():
    g = torch.Generator().manual_seed(2)
    group = torch.randint(-1, 8, (100,), generator=g) * 3
    group[group < 0] = -1
    for th in (0, 5, 13, 50):
        got = remove_small_groups(group, th).tolist()
        assert got == _naive_remove_small(group.tolist(), th)
    assert renumber_groups(group).tolist() == _naive_renumber(group.tolist())
    assert renumber_groups(torch.full((3,), -1)).tolist() == [-1, -1, -1]


def test_frame_clouds_match_naive_unprojection():
    g = torch.Generator().manual_seed(3)
    b, h, w = 2, 6, 8
    depth = (torch.rand(b, h, w, generator=g) * 2 + 0.5).float()
    depth[torch.rand(b, h, w, generator=g) < 0.2] = 0
    labels = torch.randint(0, 4, (b, h, w), generator=g, dtype=torch.int32) * 2
    K = torch.tensor([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    c2w[1, :3, 3] = torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)
    got = frame_clouds(depth.double(), labels, K, c2w, voxel_size=0.1)
    for f in range(b):
        coord, group = [], []
        for v in range(h):
            for u in range(w):
                z = float(depth[f, v, u])
                if z == 0:
                    continue
                x, y = (u - 3.5) * z / 6.0, (v - 2.5) * z / 6.0
                t = c2w[f, :3, 3].tolist()
                coord.append((x + t[0], y + t[1], z + t[2]))
                group.append(int(labels[f, v, u]) - 1)
        group = _naive_renumber(group)
        keep = _naive_voxelize(coord, 0.1)
        cloud = got.cloud(f)
        assert cloud.group.tolist() == [group[i] for i in keep]
        torch.testing.assert_close(cloud.coord, torch.tensor([coord[i] for i in keep]).double())


# ----------------------------------------------------------------------------- relabel


def test_unlabelled_points_take_their_match_and_do_not_vote():
    ref = torch.tensor([0, 0, -1, 1])
    src = torch.tensor([-1, -1, -1, 0, 0])  # points 0-2 unlabelled, group 0 = points 3, 4
    m = Matches(torch.tensor([0, 1, 3, 4]), torch.tensor([0, 2, 3, 3]))  # point 2 unmatched
    out = relabel_by_overlap(ref, src, m)
    # 0 fills from a labelled point, 1 from an unlabelled one, 2 has no match; group 0 (shifted
    # to 2) has both points on ref group 1 of size 1: 2 / min(1, 2) >= 0.5 → merged into 1.
    assert out.tolist() == [0, -1, -1, 1, 1]


def test_relabel_ties_go_to_the_group_met_first():
    ref = torch.tensor([5, 3, 5, 3])
    src = torch.tensor([0, 0, 0, 0])
    m = Matches(torch.arange(4), torch.tensor([1, 0, 2, 3]))  # votes 3, 5, 5, 3: a 2-2 tie
    assert relabel_by_overlap(ref, src, m).tolist() == [3, 3, 3, 3]  # 3 was met first


def test_relabel_threshold_is_inclusive():
    ref = torch.tensor([0, 0, 0, 0])
    src = torch.tensor([0, 0, 0, 0, 0, 0, 0, 0])  # size 8, overlap 2 with ref group of 4
    m = Matches(torch.tensor([0, 1]), torch.tensor([0, 1]))
    assert set(relabel_by_overlap(ref, src, m, ratio=0.5).tolist()) == {0}  # 2 / 4 = 0.5
    assert set(relabel_by_overlap(ref, src, m, ratio=0.51).tolist()) == {1}  # shifted, kept


@pytest.mark.parametrize("seed", range(8))
def test_relabel_matches_naive(seed):
    g = torch.Generator().manual_seed(seed)
    ref = torch.randint(-1, 5, (40,), generator=g)
    src = torch.randint(-1, 4, (30,), generator=g)
    hit = torch.rand(30, generator=g) < 0.7
    m = Matches(hit.nonzero()[:, 0], torch.randint(0, 40, (int(hit.sum()),), generator=g))
    pairs = list(zip(m.src_idx.tolist(), m.ref_idx.tolist()))
    for ratio in (0.3, 0.5, 1.0):
        got = relabel_by_overlap(ref, src, m, ratio).tolist()
        assert got == _naive_relabel(ref.tolist(), src.tolist(), pairs, ratio)


def test_match_points_is_strict_and_nearest():
    src = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    ref = torch.tensor([[0.07, 0, 0], [0.02, 0, 0], [1.1, 0, 0], [2.075, 0, 0]])
    m = match_points(src, ref, 0.075)
    assert m.src_idx.tolist() == [0] and m.ref_idx.tolist() == [1]


# ----------------------------------------------------------------------------- pair and tree


def test_many_to_one_a_big_group_swallows_small_ones():
    big = _line(0, 100, 0)
    small = _cat(_line(0, 20, 0), _line(20, 40, 1), _line(40, 60, 2))
    m = merge_cloud_pair(_t(big), _t(small), min_group_points=10)
    assert _labels_at(m, 0, 100) == {0}  # all three small groups joined the big one
    # The other way round: the big group joins the first-met small group (a 20-20-20 tie), and
    # then the other small groups join it through the big group's new id.
    m = merge_cloud_pair(_t(small), _t(big), min_group_points=10)
    assert len(_labels_at(m, 0, 100)) == 1


def test_merges_chain_within_a_pair():
    # Cloud 0: A = voxels 0..39, C = 40..59 (disjoint). Cloud 1: B = 19..59 overlaps A by 21
    # and C by 20, so B joins A (21 / min(40, 41) >= 0.5); then C meets B under A's id and joins.
    c0 = _cat(_line(0, 40, 0), _line(40, 60, 1))
    c1 = _line(19, 60, 0)
    m = merge_cloud_pair(_t(c0), _t(c1), min_group_points=10)
    assert _labels_at(m, 0, 60) == {0}


def test_three_frames_chain_into_one_group():
    # A (frame 0) and C (frame 2) do not overlap at all; each overlaps B (frame 1) by half.
    a, b, c = _line(0, 60, 0), _line(30, 90, 0), _line(60, 120, 0)
    assert set(range(0, 60)).isdisjoint(range(60, 120))
    merged = merge_cloud_tree([_t(a), _t(b), _t(c)])
    assert _labels_at(merged, 0, 120) == {0} and merged.num_points == 120
    # Without B, A and C stay apart.
    apart = merge_cloud_tree([_t(a), _t(c)])
    assert len(_labels_at(apart, 0, 120)) == 2


def test_small_groups_are_dropped_before_the_pair():
    # X (49 points) overlaps Y by 29 / 49 > 0.5, so it would merge; at 50 points it is dropped
    # first: its points matched by Y (within 1.5 voxels: from voxel 19 on) take Y's id (the -1
    # fill), the other 19 end unlabelled.
    x, y = _line(0, 49, 0), _line(20, 80, 0)
    dropped = merge_cloud_pair(_t(x), _t(y), min_group_points=50)
    assert _labels_at(dropped, 0, 19) == {-1} and _labels_at(dropped, 19, 80) == {0}
    kept = merge_cloud_pair(_t(x), _t(y), min_group_points=49)
    assert _labels_at(kept, 0, 80) == {0}


def test_small_groups_are_dropped_at_every_level():
    # Frame 0's group G has 60 points in 30 voxels (two per voxel): it survives level 0 (60 >= 50)
    # and is re-voxelized to 30 points, so level 1 drops it. The other frames lie far away.
    g0 = _line(0, 30, 0)
    g0 = _cat(g0, ([(x + 0.001, y, z) for x, y, z in g0[0]], g0[1]))
    far = [_line(200 + 70 * k, 260 + 70 * k, 0, y=20) for k in range(3)]
    level0 = merge_cloud_pair(_t(g0), _t(far[0]))
    assert len(_labels_at(level0, 0, 30)) == 1 and -1 not in _labels_at(level0, 0, 30)
    assert level0.num_points == 90
    tree = merge_cloud_tree([_t(g0), _t(far[0]), _t(far[1]), _t(far[2])])
    assert _labels_at(tree, 0, 30) == {-1}
    assert len(_labels_at(tree, 0, 500, y=20)) == 3


def test_empty_cloud_of_groups_still_merges():
    a = LabelledCloud(torch.rand(5, 3, dtype=torch.float64), torch.full((5,), -1))
    m = merge_cloud_pair(a, a)
    assert set(m.group.tolist()) == {-1}


@pytest.mark.parametrize("seed", range(6))
def test_pair_and_tree_match_naive(seed):
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(5, 3, generator=g, dtype=torch.float64) * 0.6
    num = 1 + seed % 5
    clouds = [_random_cloud(g, 150, centres) for _ in range(num)]
    kw = {"voxel_size": 0.08, "min_group_points": 6}
    got = merge_cloud_tree([LabelledCloud(c, gr) for c, gr in clouds], **kw)
    naive = _naive_tree(
        [([tuple(p) for p in c.tolist()], gr.tolist()) for c, gr in clouds],
        voxel=0.08,
        th=6,
    )
    assert _l(got) == naive
    assert len(set(got.group.tolist())) > 1  # the case is not trivial


@pytest.mark.parametrize("num", range(1, 10))
def test_streaming_tree_equals_level_by_level(num):
    g = torch.Generator().manual_seed(100 + num)
    centres = torch.rand(4, 3, generator=g, dtype=torch.float64) * 0.6
    clouds = [LabelledCloud(*_random_cloud(g, 80, centres)) for _ in range(num)]
    merger = CloudTreeMerger(voxel_size=0.08, min_group_points=5)
    for c in clouds:
        merger.push(c)
        assert merger.num_nodes <= math.floor(math.log2(merger.num_clouds)) + 1
    streamed = merger.finish()
    batch = merge_cloud_tree(clouds, voxel_size=0.08, min_group_points=5)
    assert torch.equal(streamed.coord, batch.coord) and torch.equal(streamed.group, batch.group)


# ----------------------------------------------------------------------------- the scene


def test_transfer_within_0_6_m():
    cloud = LabelledCloud(torch.tensor([[0.0, 0, 0], [5.0, 0, 0]]), torch.tensor([3, 8]))
    pts = torch.tensor([[0.599, 0, 0], [0.601, 0, 0], [5.0, 0.3, 0], [2.5, 0, 0]])
    assert transfer_labels(pts, cloud).tolist() == [0, -1, 1, -1]
    assert transfer_labels(pts, cloud, max_distance=3.0).tolist() == [0, 0, 1, 0]


@pytest.mark.parametrize("seed", range(3))
def test_transfer_matches_naive(seed):
    g = torch.Generator().manual_seed(seed)
    coord = torch.rand(40, 3, generator=g, dtype=torch.float64) * 3
    cloud = LabelledCloud(coord, torch.randint(-1, 6, (40,), generator=g))
    pts = torch.rand(100, 3, generator=g, dtype=torch.float64) * 4 - 0.5
    got = transfer_labels(pts, cloud).tolist()
    assert got == _naive_transfer(pts.tolist(), _l(cloud))


def test_ensemble_joins_superpoints_to_groups():
    # Group 0 = points 0..9; group 1 = points 10..14 (5 points, under 20 → dropped first).
    group = torch.tensor([0] * 10 + [1] * 5 + [-1] * 10)
    sp = torch.tensor([0] * 4 + [1] * 4 + [2] * 2 + [3] * 5 + [2] * 6 + [4] * 4)
    out = ensemble_superpoints(group, sp, min_points=5)
    # sp 0, 1 inside group 0; sp 2 overlaps it by 2 / min(10, 8) < 0.5 → its own instance;
    # sp 3 is group 1 (kept at min_points=5) exactly; sp 4 has no group → its own instance.
    assert out.tolist() == [0] * 8 + [2] * 2 + [1] * 5 + [2] * 6 + [3] * 4
    dropped = ensemble_superpoints(group, sp, min_points=20)  # both groups dropped
    assert renumber_groups(dropped).tolist() == renumber_groups(sp).tolist()


@pytest.mark.parametrize("seed", range(4))
def test_ensemble_matches_naive(seed):
    g = torch.Generator().manual_seed(seed)
    group = torch.randint(-1, 6, (200,), generator=g)
    sp = torch.randint(0, 30, (200,), generator=g)
    got = ensemble_superpoints(group, sp, min_points=30, ratio=0.3).tolist()
    assert got == _naive_ensemble(group.tolist(), sp.tolist(), th=30, ratio=0.3)


def test_stage_batch_equals_streaming_and_runs_on_fake_cuda():
    g = torch.Generator().manual_seed(7)
    centres = torch.rand(4, 3, generator=g, dtype=torch.float64) * 0.6
    clouds = [LabelledCloud(*_random_cloud(g, 120, centres)) for _ in range(5)]
    points = torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.8
    superpoint = torch.randint(0, 20, (300,), generator=g)
    stage = SAM3DMergeStage(voxel_size=0.08, min_group_points=5, ensemble=True)
    cpu = stage(clouds, points, superpoint)
    merger = stage.start()
    for c in clouds:
        merger.push(c)
    assert torch.equal(stage.finish(merger.finish(), points, superpoint), cpu)
    with fake_cuda():
        moved = [LabelledCloud(c.coord.to("cuda"), c.group.to("cuda")) for c in clouds]
        gpu = stage(moved, points.to("cuda"), superpoint.to("cuda"))
        assert gpu.device.type == "cuda"
        gpu = gpu.cpu()
    assert torch.equal(gpu, cpu)


def test_frame_clouds_on_fake_cuda_equal_cpu():
    g = torch.Generator().manual_seed(4)
    depth = torch.rand(2, 5, 6, generator=g) + 0.5
    labels = torch.randint(0, 3, (2, 5, 6), generator=g)
    K = torch.tensor([[4.0, 0, 2.5], [0, 4.0, 2.0], [0, 0, 1]])
    c2w = torch.eye(4).repeat(2, 1, 1)
    cpu = frame_clouds(depth, labels, K, c2w, 0.1)
    with fake_cuda():
        gpu = frame_clouds(depth.cuda(), labels.cuda(), K.cuda(), c2w.cuda(), 0.1)
        gpu = [t.cpu() for t in gpu]
    for a, b in zip(cpu, gpu):
        assert torch.equal(a, b)


# ----------------------------------------------------------------------------- errors


def test_bad_inputs_raise_input_errors():
    pts = torch.zeros(3, 3)
    with pytest.raises(InputError, match=r"coord must be \(P, 3\)"):
        voxelize(torch.zeros(3, 2), V)
    with pytest.raises(InputError, match="voxel_size must be a number > 0"):
        voxelize(pts, 0)
    with pytest.raises(InputError, match="int64"):
        remove_small_groups(torch.zeros(3, dtype=torch.int32), 5)
    with pytest.raises(InputError, match=r"ratio must be a number in \(0, 1\]"):
        relabel_by_overlap(
            torch.zeros(3).long(), torch.zeros(3).long(), Matches(*[torch.zeros(0).long()] * 2), 0
        )
    with pytest.raises(InputError, match="one id per point"):
        merge_cloud_pair(
            LabelledCloud(pts, torch.zeros(2).long()), LabelledCloud(pts, torch.zeros(3).long())
        )
    with pytest.raises(InputError, match=r"depth must be \(B, H, W\)"):
        frame_clouds(torch.ones(4, 4), torch.ones(4, 4).long(), torch.eye(3), torch.eye(4)[None])
    with pytest.raises(InputError, match="labels must be"):
        frame_clouds(
            torch.ones(1, 4, 4), torch.ones(1, 4, 3).long(), torch.eye(3), torch.eye(4)[None]
        )
    with pytest.raises(InputError, match="at least one frame"):
        SAM3DMergeStage()([], torch.zeros(1, 3))
    with pytest.raises(InputError, match="no cloud was pushed"):
        CloudTreeMerger().finish()
    with pytest.raises(InputError, match="superpoint ids must be >= 0"):
        ensemble_superpoints(torch.zeros(2).long(), torch.tensor([-1, 0]))
    with pytest.raises(InputError, match=r"merge\.ratio"):
        SAM3DMergeStage(ratio=1.5)
    with pytest.raises(InputError, match="needs the scene's superpoints"):
        SAM3DMergeStage(ensemble=True).finish(LabelledCloud(pts, torch.zeros(3).long()), pts)
    nb = nearest_neighbors(pts, torch.zeros(0, 3))
    assert nb.index.tolist() == [-1, -1, -1] and np.isinf(nb.distance.numpy()).all()
