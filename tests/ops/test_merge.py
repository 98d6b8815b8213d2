"""Merging: overlaps, ratios, greedy matching, pair merge, tree merge, refinement vs naive loops."""

import itertools

import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.groups import (
    BestView,
    Groups,
    carry_groups,
    check_groups,
    concat_groups,
    empty_groups,
    make_groups,
)
from ovmap.ops.lift import LiftedMasks
from ovmap.ops.matching import greedy_match
from ovmap.ops.merge import TreeMerger, merge_frame_pair, refine_voxel
from ovmap.ops.overlap import overlap_counts, overlap_ratio
from ovmap.stages.lift import LiftResult, groups_from_lift, groups_per_frame
from ovmap.stages.merge import MergeStage
from tests.ops.tree_oracle import merge_tree

BACKENDS = ["numba", "torch"]

# ----------------------------------------------------------------------------- helpers


def _random_groups(g, num_points=40, max_groups=6, frame=0, p_in=0.35):
    """Random groups: each a random window of points with holes, votes 1..3."""
    num = int(torch.randint(0, max_groups + 1, (1,), generator=g))
    pts, grp, vot = [], [], []
    for k in range(num):
        lo = int(torch.randint(0, num_points, (1,), generator=g))
        width = int(torch.randint(2, num_points // 2, (1,), generator=g))
        cand = torch.arange(lo, min(lo + width, num_points))
        keep = cand[torch.rand(cand.shape[0], generator=g) < 1 - p_in / 2]
        if keep.numel() == 0:
            keep = cand[:1]
        pts.append(keep)
        grp.append(torch.full_like(keep, k))
        vot.append(torch.randint(1, 4, keep.shape, generator=g))
    if num == 0:
        return empty_groups()
    score = torch.randint(1, 6, (num,), generator=g).float()  # ties on purpose
    return make_groups(
        torch.cat(pts),
        torch.cat(grp),
        score,
        torch.full((num,), frame),
        torch.arange(1, num + 1),
        votes=torch.cat(vot),
    )


def _to_py(groups: Groups):
    """[(frozenset of (point, votes), score, best_frame, best_label)] per group."""
    out = []
    for k in range(groups.num_groups):
        sel = groups.group_idx == k
        entries = frozenset(zip(groups.point_idx[sel].tolist(), groups.votes[sel].tolist()))
        out.append(
            (
                entries,
                float(groups.score[k]),
                int(groups.best_frame[k]),
                int(groups.best_label[k]),
            )
        )
    return out


def _naive_pair(a, b, threshold, rule, compare="gt"):
    """merge_2_frames_FGP as we read it in the released OV-MAP code, on python dicts
    (consistency with our reading, not fidelity)."""
    if rule == "none":
        return a + b
    pa = [dict(e[0]) for e in a]
    pb = [dict(e[0]) for e in b]
    cands = []
    for i, j in itertools.product(range(len(a)), range(len(b))):
        inter = len(pa[i].keys() & pb[j].keys())
        if inter == 0:
            continue
        na, nb = len(pa[i]), len(pb[j])
        denom = {"ovmap": max(na, nb), "min_ratio": min(na, nb), "iou": na + nb - inter}[rule]
        ratio = inter / denom
        ok = ratio > threshold if compare == "gt" else ratio >= threshold
        if ok:
            cands.append((ratio, i, j))
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    used_a, used_b, out = set(), set(), []
    for _, i, j in cands:
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pts = dict(pa[i])
        for p, v in pb[j].items():
            pts[p] = pts.get(p, 0) + v
        win = a[i] if a[i][1] >= b[j][1] else b[j]
        out.append((frozenset(pts.items()), win[1], win[2], win[3]))
    out += [a[i] for i in range(len(a)) if i not in used_a]
    out += [b[j] for j in range(len(b)) if j not in used_b]
    return out


def _naive_tree(frames, threshold, rule, compare="gt"):
    nodes = list(frames)
    while len(nodes) > 1:
        nxt = [
            _naive_pair(nodes[i], nodes[i + 1], threshold, rule, compare)
            for i in range(0, len(nodes) - 1, 2)
        ]
        if len(nodes) % 2:
            nxt.append(nodes[-1])
        nodes = nxt
    return nodes[0]


def _assert_same(x: Groups, y: Groups):
    for f in ("point_idx", "group_idx", "votes"):
        assert torch.equal(getattr(x, f), getattr(y, f)), f
    for f in BestView._fields:
        u, v = getattr(x.best, f), getattr(y.best, f)
        assert (u is None and v is None) or torch.equal(u, v), f


def _frames(seed, t, num_points=40):
    g = torch.Generator().manual_seed(seed)
    return [_random_groups(g, num_points, frame=i) for i in range(t)]


# ----------------------------------------------------------------------------- construction


def test_make_groups_folds_and_sorts():
    g = make_groups(
        torch.tensor([5, 1, 5, 3]),
        torch.tensor([1, 0, 1, 1]),
        torch.tensor([2.0, 3.0]),
        torch.tensor([4, 4]),
        torch.tensor([1, 2]),
        votes=torch.tensor([1, 2, 3, 1]),
    )
    assert g.point_idx.tolist() == [1, 3, 5]
    assert g.group_idx.tolist() == [0, 1, 1]
    assert g.votes.tolist() == [2, 1, 4]
    assert g.sizes().tolist() == [1, 2]
    check_groups(g)


def test_check_groups_rejects_unsorted():
    bad = Groups(*[torch.tensor(x) for x in ([3, 1], [0, 0], [1, 1])], BestView(torch.ones(1),
                 torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.long)))  # fmt: skip
    with pytest.raises(InputError, match="sorted"):
        check_groups(bad)
    with pytest.raises(InputError, match="group_idx"):
        make_groups(
            torch.tensor([0]),
            torch.tensor([2]),
            torch.ones(1),
            torch.tensor([0]),
            torch.tensor([1]),
        )


def test_groups_from_lift_and_per_frame():
    t = torch.tensor
    # masks: frame 0 label 1 (points 3, 4), frame 2 labels 1, 3 (point 5; points 1, 2)
    lifted = LiftedMasks(
        t([4, 5, 3, 2, 1]),
        t([0, 1, 0, 2, 2]),
        t([0, 2, 2]),
        t([1, 1, 3]),
        t([10, 20, 30]),
        t([2, 1, 2]),
    )
    res = LiftResult(lifted, t([12.0, 21.0, 32.0]), t([100, 120, 120]))
    whole = groups_from_lift(res)
    check_groups(whole)
    assert whole.point_idx.tolist() == [3, 4, 5, 1, 2]
    assert whole.best_frame.tolist() == [100, 120, 120]
    frames = groups_per_frame(res, num_frames=4)
    assert [f.num_groups for f in frames] == [1, 0, 2, 0]
    assert frames[2].group_idx.tolist() == [0, 1, 1]
    assert frames[2].best_label.tolist() == [1, 3]
    assert frames[2].score.tolist() == [21.0, 32.0]
    for f in frames:
        check_groups(f)


def test_concat_groups():
    a, b = _frames(0, 2)
    c = concat_groups([a, b])
    check_groups(c)
    assert _to_py(c) == _to_py(a) + _to_py(b)


# ----------------------------------------------------------------------------- overlaps


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", range(8))
def test_overlap_counts_and_ratio_match_naive(backend, seed):
    a, b = _frames(seed, 2)
    if seed == 0:  # groups that overlap inside one node, too
        a = concat_groups([a, a])
    ov = overlap_counts(a, b, backend=backend)
    sa, sb = a.sizes(), b.sizes()
    want = {}
    for i, j in itertools.product(range(a.num_groups), range(b.num_groups)):
        pi = set(a.point_idx[a.group_idx == i].tolist())
        pj = set(b.point_idx[b.group_idx == j].tolist())
        if pi & pj:
            want[(i, j)] = (
                len(pi & pj),
                len(pi & pj) / max(len(pi), len(pj)),
                len(pi & pj) / min(len(pi), len(pj)),
            )
    got_pairs = list(zip(ov.a_idx.tolist(), ov.b_idx.tolist()))
    assert got_pairs == sorted(want)
    assert ov.count.tolist() == [want[p][0] for p in got_pairs]
    r_ov = overlap_ratio(ov.count, sa[ov.a_idx], sb[ov.b_idx], "ovmap")
    r_min = overlap_ratio(ov.count, sa[ov.a_idx], sb[ov.b_idx], "min_ratio")
    r_iou = overlap_ratio(ov.count, sa[ov.a_idx], sb[ov.b_idx], "iou")
    assert r_ov.tolist() == [want[p][1] for p in got_pairs]
    assert r_min.tolist() == [want[p][2] for p in got_pairs]
    sizes = {(i, j): (int(sa[i]), int(sb[j])) for i, j in got_pairs}
    assert r_iou.tolist() == [
        want[p][0] / (sizes[p][0] + sizes[p][1] - want[p][0]) for p in got_pairs
    ]


def test_overlap_with_empty_side():
    a, _ = _frames(1, 2)
    for backend in BACKENDS:
        ov = overlap_counts(a, empty_groups(), backend=backend)
        assert ov.a_idx.numel() == 0
        ov = overlap_counts(empty_groups(), a, backend=backend)
        assert ov.count.numel() == 0


def test_overlap_ratio_rejects_rule():
    with pytest.raises(InputError, match="ovmap\\|min_ratio\\|iou"):
        overlap_ratio(torch.tensor([1]), torch.tensor([1]), torch.tensor([1]), "dice")


# ----------------------------------------------------------------------------- greedy matching


def _sequential_greedy(a_idx, b_idx, ratio):
    cands = sorted(zip((-ratio).tolist(), a_idx.tolist(), b_idx.tolist()))
    used_a, used_b, out = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    return out


@pytest.mark.parametrize("seed", range(30))
def test_greedy_match_equals_sequential_loop(seed):
    g = torch.Generator().manual_seed(seed)
    na, nb = (
        int(torch.randint(1, 12, (1,), generator=g)),
        int(torch.randint(1, 12, (1,), generator=g)),
    )
    pairs = torch.tensor(list(itertools.product(range(na), range(nb))))
    pairs = pairs[torch.rand(pairs.shape[0], generator=g) < 0.5]
    pairs = pairs[torch.randperm(pairs.shape[0], generator=g)]  # any input order
    ratio = torch.randint(1, 5, (pairs.shape[0],), generator=g).double() / 4  # many ties
    m = greedy_match(pairs[:, 0], pairs[:, 1], ratio)
    assert list(zip(m.a_idx.tolist(), m.b_idx.tolist())) == _sequential_greedy(
        pairs[:, 0], pairs[:, 1], ratio
    )


def test_greedy_match_chain_needs_several_rounds():
    # a0-b0 0.9, a1-b0 0.95, a1-b1 0.8, a2-b1 0.85, a2-b2 0.7: accept (1,0), then (2,1); a0, b2 left
    a = torch.tensor([0, 1, 1, 2, 2])
    b = torch.tensor([0, 0, 1, 1, 2])
    r = torch.tensor([0.9, 0.95, 0.8, 0.85, 0.7], dtype=torch.float64)
    m = greedy_match(a, b, r)
    assert list(zip(m.a_idx.tolist(), m.b_idx.tolist())) == [(1, 0), (2, 1)]
    assert greedy_match(a[:0], b[:0], r[:0]).a_idx.numel() == 0


# ----------------------------------------------------------------------------- pair merge


def _box(points, score, frame, label=1):
    p = torch.tensor(points)
    return make_groups(
        p,
        torch.zeros_like(p),
        torch.tensor([float(score)]),
        torch.tensor([frame]),
        torch.tensor([label]),
    )


def test_same_object_from_two_frames_merges():
    a = _box(range(10), 5, 0)
    b = _box(range(4, 14), 9, 1, label=3)  # overlap 6 / max(10, 10) = 0.6
    m = merge_frame_pair(a, b)
    assert m.num_groups == 1
    assert m.point_idx.tolist() == list(range(14))
    assert m.votes.tolist() == [1] * 4 + [2] * 6 + [1] * 4
    assert (m.score.item(), m.best_frame.item(), m.best_label.item()) == (9.0, 1, 3)
    assert merge_frame_pair(a, b, threshold=0.6).num_groups == 2  # OR must exceed the threshold
    assert merge_frame_pair(a, b, threshold=0.6, compare="ge").num_groups == 1  # released: >=


def test_big_mask_keeps_small_one_apart_under_ovmap_rule():
    big = _box(range(100), 50, 0)
    small = _box(range(20), 5, 1)  # |small ∩ big| / |big| = 0.2 < 0.3, / |small| = 1
    ov = merge_frame_pair(big, small, rule="ovmap", threshold=0.3)
    assert ov.num_groups == 2
    assert ov.sizes().tolist() == [100, 20]
    sam = merge_frame_pair(big, small, rule="min_ratio", compare="ge")
    assert sam.num_groups == 1 and sam.sizes().tolist() == [100]
    assert sam.votes.sum().item() == 120


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "rule,threshold,compare",
    [
        ("ovmap", 0.3, "gt"),
        ("ovmap", 0.2, "ge"),
        ("min_ratio", 0.5, "ge"),
        ("iou", 0.3, "gt"),
        ("none", None, "gt"),
    ],
)
@pytest.mark.parametrize("seed", range(6))
def test_merge_frame_pair_matches_naive(backend, rule, threshold, compare, seed):
    a, b = _frames(seed, 2)
    if seed % 2:
        a = merge_frame_pair(a, _frames(seed + 100, 1)[0])  # a node with overlapping groups
    m = merge_frame_pair(a, b, threshold, rule, backend=backend, compare=compare)
    check_groups(m)
    thr = 0.3 if threshold is None else threshold
    assert _to_py(m) == _naive_pair(_to_py(a), _to_py(b), thr, rule, compare)


def test_compare_ge_merges_exact_ties_gt_does_not():
    a = _box(range(10), 1, 0)
    b = _box(range(7, 17), 1, 1)  # 3 / 10 = 0.3 exactly
    assert merge_frame_pair(a, b, 0.3, compare="gt").num_groups == 2
    assert merge_frame_pair(a, b, 0.3, compare="ge").num_groups == 1
    assert MergeStage(threshold=0.3, compare="ge")([a, b]).num_groups == 1


@pytest.mark.parametrize("seed", range(4))
def test_backends_identical(seed):
    frames = _frames(seed, 9, num_points=60)
    _assert_same(merge_tree(frames, backend="numba"), merge_tree(frames, backend="torch"))


def test_merge_is_deterministic():
    frames = _frames(3, 13)
    _assert_same(merge_tree(frames), merge_tree(frames))


# ----------------------------------------------------------------------------- tree


@pytest.mark.parametrize("rule", ["ovmap", "min_ratio", "none"])
def test_merge_tree_matches_naive_tree(rule):
    compare = "ge" if rule == "min_ratio" else "gt"
    for t in (1, 2, 3, 5, 8, 11):
        frames = _frames(t, t)
        got = merge_tree(frames, rule=rule, compare=compare)
        check_groups(got)
        thr = 0.5 if rule == "min_ratio" else 0.3
        assert _to_py(got) == _naive_tree([_to_py(f) for f in frames], thr, rule, compare)


@pytest.mark.parametrize(
    "rule,compare", [("ovmap", "gt"), ("ovmap", "ge"), ("min_ratio", "ge"), ("none", "gt")]
)
def test_tree_merger_equals_merge_tree_for_every_length(rule, compare):
    frames = _frames(7, 40)
    merger = TreeMerger(rule=rule, compare=compare)
    for t in range(1, 41):
        merger.push(frames[t - 1])
        assert merger.num_nodes == bin(t).count("1")  # O(log T) nodes held
        _assert_same(merger.current(), merge_tree(frames[:t], rule=rule, compare=compare))
    _assert_same(merger.finish(), merge_tree(frames, rule=rule, compare=compare))
    assert merger.num_nodes == 0


def test_tree_merger_pairing_follows_frames():
    # Frames 0..4 each one group with a point set that only overlaps its tree sibling, so the
    # grouping of the final result reveals the pairing: ((0,1),(2,3)),4 ->
    frames = [_box([10 * (f // 2) + k for k in range(5)], f, f) for f in range(5)]
    merger = TreeMerger()
    for f in frames:
        merger.push(f)
    got = merger.finish()
    _assert_same(got, merge_tree(frames))
    assert got.sizes().tolist() == [5, 5, 5]
    assert got.votes.tolist() == [2] * 10 + [1] * 5


def test_errors():
    a = _frames(0, 1)[0]
    with pytest.raises(InputError, match=r"merge.rule must be one of ovmap, min_ratio, iou, none"):
        merge_frame_pair(a, a, rule="dice")
    with pytest.raises(InputError, match=r"rule=min_ratio.*baseline_sam3d"):
        merge_frame_pair(a, a, rule="sam3d")
    with pytest.raises(InputError, match=r"merge.compare must be one of gt, ge"):
        merge_frame_pair(a, a, compare=">")
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(InputError, match=r"merge.threshold must be in \(0, 1\]"):
            TreeMerger(threshold=bad)
    with pytest.raises(InputError, match="at least one"):
        MergeStage()([])
    with pytest.raises(InputError, match="no frame was pushed"):
        TreeMerger().finish()
    with pytest.raises(InputError, match=r"merge.rule must be one of ovmap, min_ratio, iou, none"):
        MergeStage(rule="max")
    with pytest.raises(InputError, match=r"merge.threshold must be in \(0, 1\]"):
        MergeStage(threshold=2.0)


# ----------------------------------------------------------------------------- refinement


def _naive_refine(groups, points, voxel):
    cell = [tuple(c) for c in torch.floor(points.double() / voxel).long().tolist()]
    out = []
    for entries, score, frame, label in _to_py(groups):
        per_voxel = {}
        for p, v in entries:
            per_voxel[cell[p]] = per_voxel.get(cell[p], 0) + v
        pts = frozenset((p, per_voxel[cell[p]]) for p in range(len(cell)) if cell[p] in per_voxel)
        out.append((pts, score, frame, label))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_refine_voxel_matches_naive(seed):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(40, 3, generator=g)
    groups = merge_tree(_frames(seed, 4))
    got = refine_voxel(groups, points, 0.3)
    check_groups(got)
    assert _to_py(got) == _naive_refine(groups, points, 0.3)


def test_refine_voxel_is_identity_at_quarter_voxel():
    # a 2.5 cm grid and a 0.75 cm voxel: one point per voxel, so nothing changes
    xyz = torch.stack(torch.meshgrid(*[torch.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = xyz * 0.025 + 0.001
    frames = _frames(2, 5, num_points=points.shape[0])
    groups = merge_tree(frames)
    _assert_same(refine_voxel(groups, points, 0.0075), groups)
    stage = MergeStage(refine_voxel=0.0075)
    _assert_same(stage(frames, points), groups)
    with pytest.raises(InputError, match="needs the points"):
        stage(frames)


def test_merge_stage_streaming_equals_batch():
    frames = _frames(5, 17)
    stage = MergeStage(rule="ovmap", threshold=0.2)
    merger = stage.start()
    for f in frames:
        merger.push(f)
    _assert_same(stage.refine(merger.finish(), None), stage(frames))
    assert MergeStage(rule="min_ratio").threshold == 0.5


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_merge_on_cuda_equals_cpu():
    frames = _frames(4, 9, num_points=60)

    def to(g, device):
        return Groups(*[x.to(device) for x in g[:3]], g.best.to(device))

    cuda = [to(f, "cuda") for f in frames]
    got = merge_tree(cuda)
    assert got.point_idx.is_cuda
    _assert_same(to(got, "cpu"), merge_tree(frames))


# ----------------------------------------------------------------------------- empty frames


@pytest.mark.parametrize("seed", range(6))
def test_skip_empty_frames_pairs_only_the_frames_with_groups(seed):
    # The released code drops a frame whose filtered cloud is empty before its tree, so the
    # pairing runs over the remaining frames (consistency with merge_tree on those frames).
    frames = _frames(seed, 9)
    frames[1] = frames[4] = empty_groups()
    kept = [f for f in frames if f.num_groups]
    want = merge_tree(kept, 0.2, compare="ge")
    stream = TreeMerger(0.2, compare="ge", skip_empty=True)
    for f in frames:
        stream.push(f)
    _assert_same(stream.finish(), want)
    _assert_same(MergeStage(threshold=0.2, compare="ge", skip_empty_frames=True)(frames), want)
    # without the switch the empty frames are leaves and the pairing follows the frame order
    stream = TreeMerger(0.2, compare="ge")
    for f in frames:
        stream.push(f)
    _assert_same(stream.finish(), merge_tree(frames, 0.2, compare="ge"))


def test_skip_empty_frames_changes_the_pairing():
    # frames A, -, B, C with A = B + C: the release pairs (A, B) -> AB, then (AB, C) -> one
    # group; with an empty leaf the pairs are (A, -) and (B, C), then A takes B one-to-one and
    # C stays apart.
    one = torch.ones(1)

    def g(pts, s):
        return make_groups(torch.tensor(pts), torch.zeros(len(pts), dtype=torch.long), one * s,
                           torch.tensor([s]), torch.tensor([1]))  # fmt: skip

    a, b, c = g(list(range(10)), 0), g([0, 1, 2, 3, 4], 2), g([5, 6, 7, 8, 9], 3)
    frames = [a, empty_groups(), b, c]
    assert MergeStage(threshold=0.3, compare="ge", skip_empty_frames=True)(frames).num_groups == 1
    assert MergeStage(threshold=0.3, compare="ge")(frames).num_groups == 2


def test_skip_empty_frames_with_every_frame_empty():
    stream = TreeMerger(skip_empty=True)
    stream.push(empty_groups())
    stream.push(empty_groups())
    assert stream.finish().num_groups == 0
    with pytest.raises(InputError, match="no frame"):
        stream.finish()


def test_carry_groups_matches_a_loop_over_targets():
    """Consistency with the definition: target t is in group g with votes v exactly when its
    source point is; canonical order; a target without a source is in no group; best views
    kept (checked against a loop over targets)."""
    gen = torch.Generator().manual_seed(3)
    n, m, g = 30, 80, 6
    point = torch.randint(0, n, (120,), generator=gen)
    group = torch.randint(0, g, (120,), generator=gen)
    groups = make_groups(
        point,
        group,
        torch.rand(g, generator=gen),
        torch.arange(g),
        torch.ones(g, dtype=torch.int64),
    )
    source = torch.randint(-1, n, (m,), generator=gen)
    carried = carry_groups(groups, source, n)
    check_groups(carried)
    assert carried.best is groups.best
    want = set()
    members = {
        (int(p), int(q)): int(v)
        for p, q, v in zip(groups.point_idx, groups.group_idx, groups.votes)
    }
    for t in range(m):
        for q in range(g):
            if int(source[t]) >= 0 and (int(source[t]), q) in members:
                want.add((t, q, members[int(source[t]), q]))
    got = set(zip(carried.point_idx.tolist(), carried.group_idx.tolist(), carried.votes.tolist()))
    assert got == want and len(want) > 50
    with pytest.raises(InputError, match="ids below 30"):
        carry_groups(groups, torch.tensor([30]), n)
