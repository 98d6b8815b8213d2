"""Post-processing: DBSCAN splitting and kNN smoothing against naive loops; removal; the stage."""

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.postprocess import (
    instance_source,
    knn_smooth,
    relabel_instances,
    remove_small,
    split_disconnected,
)
from ovmap.stages.postprocess import PostprocessStage


def _dist(points):
    p = points.double()
    return ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1).sqrt()


def _naive_dbscan(points, inst, eps, min_samples, min_fraction=None):
    d = _dist(points)
    inst = inst.tolist()
    pieces = []  # (instance, first point, members)
    for v in sorted({x for x in inst if x >= 0}):
        idx = [i for i, x in enumerate(inst) if x == v]
        nbrs = {i: [j for j in idx if d[i, j] <= eps] for i in idx}
        core = {i for i in idx if len(nbrs[i]) >= min_samples}
        label, clusters = {}, []
        for i in sorted(core):
            if i in label:
                continue
            label[i] = len(clusters)
            members, stack = [i], [i]
            while stack:
                x = stack.pop()
                for y in nbrs[x]:
                    if y in core and y not in label:
                        label[y] = label[i]
                        members.append(y)
                        stack.append(y)
            clusters.append(members)
        for i in idx:
            near = [j for j in nbrs[i] if j in core]
            if i not in core and near:
                j = min(near, key=lambda j: (float(d[i, j]), j))
                clusters[label[j]].append(i)
        largest = max((len(c) for c in clusters), default=0)
        for c in clusters:
            if min_fraction is None or len(c) >= min_fraction * largest:
                pieces.append((v, min(c), c))
    out = [-1] * len(inst)
    for new, (_, _, members) in enumerate(sorted(pieces, key=lambda p: p[:2])):
        for i in members:
            out[i] = new
    return out


def _blobs(seed, n=90):
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(6, 3, generator=g) * 2
    which = torch.randint(0, 6, (n,), generator=g)
    points = centres[which] + 0.12 * torch.randn(n, 3, generator=g)
    blob_inst = torch.randint(-1, 3, (6,), generator=g)  # several blobs share an instance
    inst = blob_inst[which]
    noise = torch.rand(n, generator=g) < 0.1
    inst = torch.where(noise, torch.randint(-1, 3, (n,), generator=g), inst)
    return points, inst


@pytest.mark.parametrize("backend", ["numba", "kdtree"])
@pytest.mark.parametrize("min_fraction", [None, 0.6])
@pytest.mark.parametrize("seed", range(8))
def test_split_disconnected_matches_naive_dbscan(seed, min_fraction, backend):
    """Both implementations (voxel-grid numba kernel, k-d-tree pairs) against our naive
    DBSCAN loop (consistency with our reading of the algorithm)."""
    points, inst = _blobs(seed)
    got = split_disconnected(
        points, inst, eps=0.15, min_samples=4, min_fraction=min_fraction, backend=backend
    )
    assert got.tolist() == _naive_dbscan(points, inst, 0.15, 4, min_fraction)


@pytest.mark.parametrize("seed", range(4))
def test_split_kernel_dense_cells_match_the_kdtree_path(seed):
    """Dense clouds (many points in a half-eps cell: the kernel's pair-free core and union
    shortcuts) and sparse ones (neighbour scans): the numba kernel gives the k-d-tree path's
    clusters, border points and noise (consistency of our two implementations)."""
    g = torch.Generator().manual_seed(seed)
    n = 6000 if seed % 2 else 1500
    points = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 1.0, 0.4 + seed])
    inst = torch.randint(-1, 4, (n,), generator=g)
    for eps, min_samples in ((0.05, 3), (0.12, 8), (0.3, 40)):
        a, b = (
            split_disconnected(points, inst, eps, min_samples, backend=x)
            for x in ("numba", "kdtree")
        )
        assert torch.equal(a, b)
    for backend in ("numba", "kdtree"):  # every point noise: no piece, no crash
        assert (split_disconnected(points, inst, 0.001, 50, 0.6, backend=backend) == -1).all()


def test_split_backends_agree_on_a_room():
    """The voxel-grid kernel and the k-d-tree path on a synthetic room cut into its GT
    instances, then with the instances merged pairwise (so pieces must split)."""
    from ovmap.synthetic import make_synthetic_scene

    scene = make_synthetic_scene("tiny", seed=3)
    inst = torch.unique(scene.gt.instance_ids, return_inverse=True)[1] - 1  # 0 = unlabelled
    for labels in (inst, torch.where(inst >= 0, inst // 2, -1)):
        a, b = (
            split_disconnected(scene.points, labels, 0.1, 5, 0.6, backend=x)
            for x in ("numba", "kdtree")
        )
        assert int(a.max()) > 5
        assert torch.equal(a, b)
    with pytest.raises(InputError, match="unknown DBSCAN backend"):
        split_disconnected(scene.points, inst, backend="sklearn")


def test_split_two_boxes_of_one_instance():
    # one instance made of two separated 2 cm grids, plus a stray point (noise)
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 2, indexing="ij"), -1).reshape(-1, 2)
    grid = torch.cat([grid * 0.02, torch.zeros(16, 1)], 1)
    points = torch.cat([grid, grid + torch.tensor([1.0, 0, 0]), torch.tensor([[3.0, 0, 0]])])
    inst = torch.full((33,), 7)
    for backend in ("numba", "kdtree"):
        out = split_disconnected(points, inst, eps=0.05, min_samples=3, backend=backend)
        assert out.tolist() == [0] * 16 + [1] * 16 + [-1]
        # other instances are never joined to the pieces, however close
        inst2 = inst.clone()
        inst2[:16] = 2
        out2 = split_disconnected(points, inst2, eps=0.05, min_samples=3, backend=backend)
        assert out2.tolist() == [0] * 16 + [1] * 16 + [-1]
        assert instance_source(inst2, out2).tolist() == [2, 7]
    assert bool((split_disconnected(points, torch.full((33,), -1)) == -1).all())


def _naive_knn(points, labels, k):
    d = _dist(points)
    out = []
    for i in range(points.shape[0]):
        nbr = torch.argsort(d[i], stable=True)[:k].tolist()
        tally = {}
        for j in nbr:
            tally[int(labels[j])] = tally.get(int(labels[j]), 0) + 1
        best = max(tally.values())
        own = int(labels[i])
        out.append(
            own if tally.get(own, 0) == best else min(x for x, c in tally.items() if c == best)
        )
    return out


@pytest.mark.parametrize("k", [1, 4, 7, 200])
@pytest.mark.parametrize("seed", range(5))
def test_knn_smooth_matches_naive(seed, k):
    points, inst = _blobs(seed, n=70)
    got = knn_smooth(points, inst, k=k)
    assert got.tolist() == _naive_knn(points, inst, min(k, 70))


def test_remove_small_and_relabel():
    pi = torch.tensor([4, 4, 4, 1, 1, -1, 9, 9, 9])
    assert remove_small(pi, min_points=3).tolist() == [0, 0, 0, -1, -1, -1, 1, 1, 1]
    assert remove_small(torch.full((3,), -1), 1).tolist() == [-1, -1, -1]
    _, kept = relabel_instances(pi, 10, 2)
    assert kept.tolist() == [1, 4, 9]


def test_postprocess_stage_tracks_sources():
    points, inst = _blobs(2)
    group = torch.where(inst >= 0, inst + 10, -1)  # group ids 10..12
    stage = PostprocessStage(dbscan_eps=0.15, dbscan_min_samples=4, min_points=5, knn_smoothing_k=5)
    res = stage.run(points, group)
    k = int(res.point_instance.max()) + 1
    assert res.source.shape == (k,)
    assert set(res.source.tolist()) <= {10, 11, 12}
    assert torch.bincount(res.point_instance[res.point_instance >= 0]).min() >= 5
    split = split_disconnected(points, group, 0.15, 4)
    smooth = knn_smooth(points, split, 5)
    want, kept = relabel_instances(smooth, int(smooth.max()) + 1, 5)
    assert torch.equal(res.point_instance, want)
    assert torch.equal(res.source, instance_source(group, split)[kept])
    assert torch.equal(stage(points, group), want)
    plain = PostprocessStage(dbscan_eps=None, min_points=3)
    assert torch.equal(plain(points, group), remove_small(group, 3))


def test_errors():
    pts, inst = torch.zeros(3, 3), torch.zeros(3, dtype=torch.long)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        split_disconnected(pts[:2], inst)
    with pytest.raises(InputError, match="eps"):
        split_disconnected(pts, inst, eps=0.0)
    with pytest.raises(InputError, match="k must be"):
        knn_smooth(pts, inst, k=0)
    with pytest.raises(InputError, match="dbscan_eps"):
        PostprocessStage(dbscan_eps=-1.0)
    with pytest.raises(InputError, match="knn_smoothing_k"):
        PostprocessStage(knn_smoothing_k=-2)


def _naive_released_smoothing(points, labels, k):
    """nearest_neighbor_smoothing of the released OV-MAP code as we read it, with loops
    (consistency with our reading, not fidelity): k nearest other points vote, -1 ignored,
    bincount-argmax (ties to the lowest label), own label kept when no neighbour is labelled."""
    out = labels.clone()
    d = torch.cdist(points.double(), points.double())
    for i in range(points.shape[0]):
        order = sorted(range(points.shape[0]), key=lambda j: (float(d[i, j]), j))
        nbrs = [j for j in order if j != i][:k]
        valid = [int(labels[j]) for j in nbrs if int(labels[j]) >= 0]
        if valid:
            counts = torch.bincount(torch.tensor(valid))
            out[i] = int(torch.argmax(counts))  # first max: the lowest label
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("k", [1, 4, 9])
def test_knn_smooth_released_matches_naive(seed, k):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(60, 3, generator=g, dtype=torch.float64).float()
    labels = torch.randint(-1, 4, (60,), generator=g)
    got = knn_smooth(points, labels, k=k, rule="released")
    assert got.tolist() == _naive_released_smoothing(points, labels, k).tolist()


def _released_loop(points, labels, k):
    """Transcription of the released ``nearest_neighbor_smoothing`` (scipy KDTree, literally
    ``neighbors[1:]``, ``np.bincount(valid).argmax()``)."""
    from scipy.spatial import KDTree

    xyz, lab = points.double().numpy(), labels.numpy()
    _, ind = KDTree(xyz).query(xyz, k=min(k + 1, len(lab)))
    out = lab.copy()
    for i, nbrs in enumerate(ind):
        nl = lab[nbrs[1:]]
        valid = nl[nl >= 0]
        if len(valid):
            out[i] = np.bincount(valid).argmax()
    return out, ind


@pytest.mark.parametrize("seed", range(3))
def test_knn_smooth_released_drops_the_first_neighbour_like_the_release(seed):
    # Coincident points (meshes with unshared vertices; the synthetic scenes have ~2 % of them):
    # the release drops the KD-tree's first neighbour, which is then sometimes a twin, not the
    # point itself (consistency with a transcription of the release's loop).
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(80, 3, generator=g, dtype=torch.float64).float()
    points = torch.cat([base, base[:30], base[:10]])  # twins and triplets
    labels = torch.randint(-1, 5, (points.shape[0],), generator=g)
    want, ind = _released_loop(points, labels, 6)
    assert (ind[:, 0] != np.arange(len(ind))).any()  # the tie case is exercised
    assert knn_smooth(points, labels, k=6, rule="released").tolist() == want.tolist()


def test_knn_rule_is_checked_and_reaches_the_stage():
    pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]])
    with pytest.raises(InputError, match="majority\\|released"):
        knn_smooth(pts, torch.tensor([0, 0, 0]), k=2, rule="vote")
    with pytest.raises(InputError, match="knn_rule"):
        PostprocessStage(knn_rule="vote")
    stage = PostprocessStage(dbscan_eps=None, min_points=1, knn_smoothing_k=2, knn_rule="released")
    assert stage(pts, torch.tensor([-1, 5, -1])).tolist() == [0, 0, 0]
