"""Instance post-processing: relabelling, DBSCAN splitting, small-instance removal, kNN smoothing.

Neighbour searches run on the CPU (scipy's cKDTree, float64); labels come back on the input's
device. Reductions go through ovmap.ops.scatter.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import KDTree, cKDTree
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.dbscan_numba import dbscan_pieces
from ovmap.ops.scatter import scatter_count, scatter_max, scatter_min
from ovmap.utils.params import choices


def relabel_instances(
    point_group: Tensor, num_groups: int, min_points: int
) -> tuple[Tensor, Tensor]:
    """Turns per-point group ids into instances 0..K-1, dropping groups under ``min_points``.

    Args:
        point_group: (N,) int64 group per point, -1 = none.
        num_groups: G, groups are 0..G-1.
        min_points: groups with fewer points are dropped (their points become -1).

    Returns:
        ``(point_instance (N,) int64, kept (K,) int64 group id of each instance)``.

    Example:
        >>> pi, kept = relabel_instances(torch.tensor([2, 2, 0, -1, 2]), 3, min_points=2)
        >>> pi.tolist(), kept.tolist()
        ([0, 0, -1, -1, 0], [2])
    """
    assigned = point_group >= 0
    sizes = torch.bincount(point_group[assigned], minlength=num_groups)  # (G,)
    keep = sizes >= min_points
    new_id = torch.cumsum(keep.long(), 0) - 1
    out = torch.full_like(point_group, -1)
    ok = assigned.clone()
    ok[assigned] = keep[point_group[assigned]]
    out[ok] = new_id[point_group[ok]]
    return out, keep.nonzero().squeeze(1)


def remove_small(point_instance: Tensor, min_points: int = 50) -> Tensor:
    """Drops instances with fewer than ``min_points`` points and renumbers the rest 0..K-1.

    Args:
        point_instance: (N,) int64 instance per point, -1 = none.
        min_points: smallest instance kept.

    Returns:
        (N,) int64, surviving instances renumbered in the order of their old ids.

    Example:
        >>> remove_small(torch.tensor([3, 3, 1, -1, 3]), min_points=2).tolist()
        [0, 0, -1, -1, 0]
    """
    _check_labels(point_instance)
    num = int(point_instance.max()) + 1 if point_instance.numel() else 0
    return relabel_instances(point_instance, max(num, 0), min_points)[0]


def instance_source(before: Tensor, after: Tensor, num_instances: int | None = None) -> Tensor:
    """Which old label each new instance came from (e.g. the group of each DBSCAN piece).

    Args:
        before: (N,) int64 labels before a step, -1 = none.
        after: (N,) int64 labels after it (each new instance lying inside one old label).
        num_instances: K; defaults to ``after.max() + 1``.

    Returns:
        (K,) int64 old label of each new instance (the largest one among its points if they
        disagree), -1 for an instance with no point.

    Example:
        >>> instance_source(torch.tensor([7, 7, 4, 4]), torch.tensor([1, 0, 2, -1])).tolist()
        [7, 7, 4]
    """
    if num_instances is None:
        num_instances = int(after.max()) + 1 if after.numel() else 0
    ok = after >= 0
    src, _ = scatter_max(before[ok], after[ok], num_instances, fill=-1)
    return src


def split_disconnected(
    points: Tensor,
    point_instance: Tensor,
    eps: float = 0.1,
    min_samples: int = 5,
    min_fraction: float | None = None,
    backend: str = "auto",
) -> Tensor:
    """DBSCAN inside every instance at once; each connected piece becomes its own instance.

    DBSCAN (Ester et al. 1996) per instance: a point is *core* when at least ``min_samples``
    points of its instance (itself included) lie within ``eps``; core points within ``eps`` of
    each other form one cluster (connected components of the core radius graph); a non-core
    point within ``eps`` of a core point joins the cluster of its nearest such core point (ties:
    lowest index — sklearn instead takes whichever cluster reaches it first); the rest is noise
    (-1). All instances run in one radius search: the instance rank is a 4th coordinate spaced
    further apart than ``eps``, so only same-instance pairs are found and their distances are
    exactly the 3D ones.

    Args:
        points: (N, 3) float scene cloud, metres.
        point_instance: (N,) int64 instance per point, -1 = none (left out).
        eps: neighbourhood radius in metres (the reference: 0.1).
        min_samples: points within ``eps`` (self included) that make a core point (reference: 5).
        min_fraction: when set, pieces smaller than this fraction of their instance's largest
            piece are dropped (the reference drops clusters < 0.6 × the largest per mask).
        backend: ``numba`` (``auto``: a voxel grid of cell ``eps``, ``ovmap.ops.dbscan_numba``)
            or ``kdtree`` (one k-d-tree radius search, scipy's connected components). The same
            clusters; numba never builds the pair list (~10× faster on a 100k-point room).

    Returns:
        (N,) int64 new instances 0..K'-1 ordered by (old instance, lowest point index of the
        piece); noise and dropped pieces -1.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [0.05, 0, 0], [1.0, 0, 0], [1.05, 0, 0]])
        >>> split_disconnected(pts, torch.tensor([3, 3, 3, 3]), eps=0.1, min_samples=2).tolist()
        [0, 0, 1, 1]
    """
    _check_cloud(points, point_instance)
    if not eps > 0:
        raise InputError(f"DBSCAN eps must be > 0 metres; got {eps}")
    if isinstance(min_samples, bool) or not isinstance(min_samples, int) or min_samples < 1:
        raise InputError(f"DBSCAN min_samples must be an int >= 1; got {min_samples!r}")
    if min_fraction is not None and not 0 < min_fraction <= 1:
        raise InputError(f"min_fraction must be in (0, 1] or None; got {min_fraction}")
    if backend not in ("auto", "numba", "kdtree"):
        raise InputError(f"unknown DBSCAN backend {backend!r}; valid: auto, numba, kdtree")
    device = point_instance.device
    out = torch.full_like(point_instance, -1)
    if backend == "kdtree":
        sel, xyz, inst, pairs = _same_instance_pairs(points, point_instance, eps)
        label = _pieces_from_pairs(xyz, pairs, int(sel.shape[0]), min_samples)
    else:
        sel, xyz, inst = _assigned(points, point_instance)
        if sel.numel() == 0:
            return out
        label = torch.from_numpy(dbscan_pieces(xyz, inst.numpy(), float(eps), int(min_samples)))
    n = int(sel.shape[0])
    if n == 0:
        return out
    num_pieces = int(label.max()) + 1
    if num_pieces == 0:  # every point noise
        return out

    # Pieces → instances ordered by (instance, first point), optionally dropping small ones.
    piece_ids, first = _first_index(label)  # pieces present, their lowest point position
    keep = torch.ones(piece_ids.shape[0], dtype=torch.bool)
    piece_inst = inst[first]
    if min_fraction is not None:
        size = scatter_count(label[label >= 0], num_pieces)[piece_ids]
        largest, _ = scatter_max(size, piece_inst, int(inst.max()) + 1, fill=0)
        keep = size >= min_fraction * largest[piece_inst]
    order = torch.argsort(piece_inst * n + first)  # (instance, first point)
    order = order[keep[order]]
    new_of_piece = torch.full((max(num_pieces, 0),), -1, dtype=torch.int64)
    new_of_piece[piece_ids[order]] = torch.arange(order.shape[0])
    new = torch.where(label >= 0, new_of_piece[label.clamp_min(0)], -1)
    out[sel.to(device)] = new.to(device)
    return out


def dbscan_clusters(
    points: Tensor, point_instance: Tensor, eps: float = 0.1, min_samples: int = 5
) -> Tensor:
    """DBSCAN inside every instance at once, labelled exactly as scikit-learn labels it.

    Core points and the clusters they form are those of ``split_disconnected``; only the
    border points and the numbering follow scikit-learn's ``DBSCAN`` (its depth-first
    ``dbscan_inner``): clusters are found in the order of their lowest core point, and a
    border point belongs to the first cluster that reaches it, i.e. of the clusters with a core
    point within ``eps`` the one whose lowest core point comes first (``split_disconnected``
    gives it to its nearest core point instead). So on one instance the labels equal
    ``DBSCAN(eps, min_samples=min_samples).fit(points).labels_`` (up to distances rounding at
    exactly ``eps``), and several instances are just as many independent runs.

    Args:
        points: (N, 3) float cloud, metres.
        point_instance: (N,) int64 instance per point, -1 = none (left out, labelled -1).
        eps: neighbourhood radius in metres (a neighbour at exactly ``eps`` counts).
        min_samples: points within ``eps`` (self included) that make a core point.

    Returns:
        (N,) int64 cluster ids 0..C-1 ordered by (instance, lowest core point), -1 for noise
        and unassigned points. Within one instance the ids rank like scikit-learn's labels.

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [3.0, 0, 0]])
        >>> dbscan_clusters(pts, torch.tensor([0, 0, 0, 0]), eps=0.06, min_samples=3).tolist()
        [0, 0, 0, -1]
    """
    _check_cloud(points, point_instance)
    if not eps > 0:
        raise InputError(f"DBSCAN eps must be > 0 metres; got {eps}")
    if isinstance(min_samples, bool) or not isinstance(min_samples, int) or min_samples < 1:
        raise InputError(f"DBSCAN min_samples must be an int >= 1; got {min_samples!r}")
    device = point_instance.device
    out = torch.full_like(point_instance, -1)
    sel, _, inst, pairs = _same_instance_pairs(points, point_instance, eps)
    n = int(sel.shape[0])
    if n == 0:
        return out
    i, j = pairs[:, 0], pairs[:, 1]
    core = scatter_count(pairs.reshape(-1), n) + 1 >= min_samples  # (n,)
    if not bool(core.any()):
        return out
    cc = core[i] & core[j]
    graph = coo_matrix(
        (np.ones(int(cc.sum()), np.int8), (i[cc].numpy(), j[cc].numpy())), shape=(n, n)
    )
    _, comp = connected_components(graph, directed=False)
    comp = torch.from_numpy(comp.astype(np.int64))  # (n,) component (singletons for non-core)
    pos = torch.arange(n)
    num_comp = int(comp.max()) + 1
    seed, _ = scatter_min(pos[core], comp[core], num_comp, fill=n)  # lowest core of each cluster
    seed_of = torch.where(core, seed[comp], n)  # (n,) own cluster's seed; n = none yet
    # A border point takes the cluster whose seed comes first among its core neighbours.
    b1, b2 = ~core[i] & core[j], core[i] & ~core[j]
    border = torch.cat([i[b1], j[b2]])
    anchor = torch.cat([j[b1], i[b2]])
    if border.numel():
        first, _ = scatter_min(seed[comp[anchor]], border, n, fill=n)
        seed_of = torch.where(core, seed_of, first)
    # Cluster ids ordered by (instance, seed): seeds are positions in ascending point order.
    has = seed_of < n
    seeds = torch.unique(seed_of[has])  # ascending
    order = torch.argsort(inst[seeds] * n + seeds)
    rank = torch.full((n + 1,), -1, dtype=torch.int64)
    rank[seeds[order]] = torch.arange(seeds.shape[0])
    out[sel.to(device)] = rank[seed_of].to(device)
    return out


KnnRule = Literal["majority", "released"]
KNN_RULES = choices(KnnRule)
"""kNN smoothing rules: ours (self and unassigned neighbours vote) and the released code's."""


def knn_smooth(
    points: Tensor, point_instance: Tensor, k: int = 20, rule: str = "majority"
) -> Tensor:
    """One vectorised pass of kNN majority smoothing of the instance labels.

    ``rule="majority"``: each point takes the most frequent label among its k nearest points of
    the cloud (itself normally among them). Unassigned neighbours (-1) count as a label of their
    own, so a point deep in unassigned space becomes unassigned; -1 is also the lowest id. Ties:
    a point keeps its own label when that label is among the most frequent, else takes the
    lowest tied id.

    ``rule="released"``: the released OV-MAP code's ``nearest_neighbor_smoothing``: the k
    nearest points *other than the point itself* vote, unassigned neighbours are ignored, the
    most frequent label wins with ties to the lowest id, and a point none of whose neighbours
    is assigned keeps its own label (so it never becomes unassigned, and an unassigned point
    with assigned neighbours joins them).

    Args:
        points: (N, 3) float scene cloud, metres.
        point_instance: (N,) int64 label per point, -1 = none.
        k: neighbours (clamped to N, or N - 1 for ``released``); the reference smooths with
            k = 80 after voting and k = 20 per frame.
        rule: ``majority`` or ``released`` (``KNN_RULES``).

    Returns:
        (N,) int64 smoothed labels (same ids, nothing renumbered).

    Example:
        >>> pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]])
        >>> knn_smooth(pts, torch.tensor([1, 2, 1, 2]), k=3).tolist()
        [1, 1, 1, 2]
        >>> knn_smooth(pts, torch.tensor([-1, 2, -1, -1]), k=1, rule="released").tolist()
        [2, 2, 2, -1]
    """
    _check_cloud(points, point_instance)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"knn smoothing k must be an int >= 1; got {k!r}")
    if rule not in KNN_RULES:
        raise InputError(f"knn smoothing rule must be one of {'|'.join(KNN_RULES)}; got {rule!r}")
    n = int(point_instance.shape[0])
    if rule == "released":
        return _knn_smooth_released(points, point_instance, min(k, n - 1))
    k = min(k, n)
    if n == 0 or k == 1:
        return point_instance.clone()
    xyz = points.detach().cpu().to(torch.float64).numpy()
    _, nbr = cKDTree(xyz).query(xyz, k=k, workers=-1)  # (N, k) by distance
    labels = point_instance.cpu()[torch.from_numpy(nbr.astype(np.int64))]  # (N, k)
    ordered = torch.sort(labels, dim=1).values  # (N, k) each row ascending
    count = torch.searchsorted(ordered, ordered, right=True) - torch.searchsorted(
        ordered, ordered
    )  # (N, k) frequency of each entry's label in its row
    own = point_instance.cpu()[:, None]
    vote = 2 * count + (ordered == own)  # own label wins ties; argmax takes the first (lowest)
    best = torch.gather(ordered, 1, torch.argmax(vote, dim=1, keepdim=True)).squeeze(1)
    return best.to(point_instance.device)


def _knn_smooth_released(points: Tensor, point_instance: Tensor, k: int) -> Tensor:
    """``knn_smooth(rule="released")``: self left out, unassigned neighbours ignored."""
    n = int(point_instance.shape[0])
    if n <= 1 or k < 1:
        return point_instance.clone()
    xyz = points.detach().cpu().to(torch.float64).numpy()
    labels = point_instance.cpu()
    nbr = knn_others(xyz, k, tree_cls=KDTree)  # (N, k), the release's tree and tie order
    votes = labels[nbr]
    return vote_labelled(votes, votes >= 0, labels).to(point_instance.device)


def knn_others(coords: np.ndarray, k: int, tree_cls: type = cKDTree, **tree_kw) -> Tensor:
    """(N, min(k, N-1)) int64 indices of each point's k nearest *other* points, by distance.

    The tree's first neighbour is left out, as the released code's
    ``nearest_neighbor_smoothing`` does with ``neighbors[1:]``: that is the point itself, except
    where coincident points tie at distance 0 and the tree lists a twin first; then the twin is
    left out and the point votes for itself. Which of equidistant points come first is the
    tree's choice, and ``scipy.spatial.KDTree`` (the release's) and ``cKDTree`` choose
    differently on the same data: pass ``tree_cls=KDTree`` for the release's lists.

    Args:
        coords: (N, D) float64 coordinates (a 4th coordinate can keep frames apart).
        k: neighbours wanted.
        tree_cls: scipy's ``cKDTree`` (default) or ``KDTree`` (the release's tie order).
        tree_kw: passed to the tree.

    Example:
        >>> knn_others(np.array([[0.0], [1.0], [3.0]]), 1).tolist()
        [[1], [0], [1]]
    """
    n = int(coords.shape[0])
    kq = min(k + 1, n)
    _, nbr = tree_cls(coords, **tree_kw).query(coords, k=kq)
    nbr = torch.from_numpy(np.asarray(nbr, dtype=np.int64).reshape(n, kq))  # (N, kq)
    return nbr[:, 1:]  # the release's neighbors[1:], even when a twin came before the point


def vote_labelled(votes: Tensor, valid: Tensor, own: Tensor) -> Tensor:
    """The most frequent valid vote of each row, ties to the lowest label; ``own`` where a row
    has no valid vote (the released code's ``np.bincount(valid).argmax()``).

    Args:
        votes: (N, k) int64 labels of each point's neighbours.
        valid: (N, k) bool which of them vote.
        own: (N,) int64 each point's current label.

    Example:
        >>> v = torch.tensor([[3, 1, 3, 1], [-1, -1, 2, 5]])
        >>> vote_labelled(v, v >= 0, torch.tensor([7, 7])).tolist()
        [1, 2]
    """
    if votes.shape[1] == 0:
        return own.clone()
    big = int(votes.max()) + 1
    ordered = torch.sort(torch.where(valid, votes, big), dim=1).values  # ignored ones sort last
    count = torch.searchsorted(ordered, ordered, right=True) - torch.searchsorted(
        ordered, ordered
    )  # (N, k) frequency of each entry's label in its row
    count = torch.where(ordered == big, 0, count)
    best = torch.gather(ordered, 1, torch.argmax(count, dim=1, keepdim=True)).squeeze(1)
    return torch.where(count.amax(dim=1) > 0, best, own)  # first maximum = lowest tied label


def _pieces_from_pairs(xyz: np.ndarray, pairs: Tensor, n: int, min_samples: int) -> Tensor:
    """(n,) int64 DBSCAN piece of every point (-1 = noise) from the same-instance pairs within
    eps: core points by count, clusters as connected components of core-core pairs, border
    points to their nearest core neighbour (ties: the lowest index)."""
    if n == 0:
        return torch.zeros(0, dtype=torch.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    core = scatter_count(pairs.reshape(-1), n) + 1 >= min_samples  # (n,)
    cc = core[i] & core[j]
    ci, cj = i[cc].numpy(), j[cc].numpy()
    graph = coo_matrix((np.ones(ci.shape[0], np.int8), (ci, cj)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    comp = torch.from_numpy(comp.astype(np.int64))
    label = torch.where(core, comp, -1)  # (n,)
    # Border points: nearest core neighbour (entries sorted by core index so ties go lowest).
    b1, b2 = ~core[i] & core[j], core[i] & ~core[j]
    border = torch.cat([i[b1], j[b2]])
    anchor = torch.cat([j[b1], i[b2]])
    if border.numel():
        order = torch.argsort(anchor, stable=True)
        border, anchor = border[order], anchor[order]
        dist = torch.from_numpy(np.linalg.norm(xyz[border.numpy()] - xyz[anchor.numpy()], axis=1))
        _, arg = scatter_min(dist, border, n)  # (n,) entry of the nearest core, -1 if none
        has = arg >= 0
        label[has] = comp[anchor[arg[has]]]
    return label


def _assigned(points: Tensor, point_instance: Tensor) -> tuple[Tensor, np.ndarray, Tensor]:
    """``sel`` (n,) the assigned points (ascending), ``xyz`` (n, 3) float64 their coordinates
    and ``inst`` (n,) their instance rank."""
    sel = (point_instance >= 0).nonzero().squeeze(1).cpu()  # (n,) assigned points, ascending
    xyz = points.detach().cpu()[sel].to(torch.float64).contiguous().numpy()  # (n, 3)
    _, inst = torch.unique(point_instance.cpu()[sel], return_inverse=True)  # (n,) rank
    return sel, xyz, inst.reshape(-1)


def _same_instance_pairs(
    points: Tensor, point_instance: Tensor, eps: float
) -> tuple[Tensor, np.ndarray, Tensor, Tensor]:
    """The one radius search both DBSCANs start from, over every instance at once.

    Returns ``sel`` (n,) the assigned points (ascending), ``xyz`` (n, 3) float64 their
    coordinates, ``inst`` (n,) their instance rank and ``pairs`` (M, 2) int64 the same-instance
    pairs within ``eps`` (positions in ``sel``). The instance rank is a 4th coordinate spaced
    further apart than ``eps``, so only same-instance pairs are found, at their 3D distances.
    """
    sel = (point_instance >= 0).nonzero().squeeze(1).cpu()  # (n,) assigned points, ascending
    if sel.numel() == 0:
        empty = torch.zeros((0, 2), dtype=torch.int64)
        return sel, np.zeros((0, 3)), sel, empty
    xyz = points.detach().cpu()[sel].to(torch.float64).numpy()  # (n, 3)
    _, inst = torch.unique(point_instance.cpu()[sel], return_inverse=True)  # (n,) rank
    spacing = 2.0 * eps + float(np.ptp(xyz, axis=0).max())
    coords = np.concatenate([xyz, inst.numpy()[:, None] * spacing], axis=1)  # (n, 4)
    pairs = torch.from_numpy(
        cKDTree(coords).query_pairs(eps, output_type="ndarray").astype(np.int64)
    ).reshape(-1, 2)  # (M, 2) same-instance pairs with |pi - pj| <= eps
    return sel, xyz, inst, pairs


def _first_index(label: Tensor) -> tuple[Tensor, Tensor]:
    """Labels >= 0 present in ``label`` (sorted) and the position of each one's first point."""
    ok = (label >= 0).nonzero().squeeze(1)
    if ok.numel() == 0:
        return ok, ok
    num = int(label.max()) + 1
    first, _ = scatter_min(ok, label[ok], num, fill=label.shape[0])
    present = first < label.shape[0]
    return present.nonzero().squeeze(1), first[present]


def _check_labels(point_instance: Tensor) -> None:
    if point_instance.ndim != 1 or point_instance.dtype not in (torch.int32, torch.int64):
        raise InputError(
            f"point_instance must be (N,) int64; got {tuple(point_instance.shape)} "
            f"{point_instance.dtype}"
        )
    if point_instance.numel() and int(point_instance.min()) < -1:
        raise InputError(f"point_instance ids must be >= -1; got {int(point_instance.min())}")


def _check_cloud(points: Tensor, point_instance: Tensor) -> None:
    _check_labels(point_instance)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] != point_instance.shape[0]:
        raise InputError(
            f"points must be (N, 3) with N = len(point_instance) = {point_instance.shape[0]}; "
            f"got {tuple(points.shape)}"
        )
