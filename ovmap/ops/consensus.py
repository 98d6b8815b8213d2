"""View-consensus mask clustering (MaskClustering, Yan et al., CVPR 2024), on OV-MAP's lifted masks.

The released MaskClustering (``PKU-EPIC/MaskClustering``, ``graph/construction.py`` and
``graph/iterative_clustering.py``) clusters every frame's 3D masks at once instead of merging
frames pairwise. Written here from reading that code, on the per-frame ``Groups`` the lift makes
(one group per 2D mask, its points the scene points the mask lifted onto):

1. **Point-in-mask labels.** In frame j every scene point carries the mask it lifted into
   (0 = none, also for a point the frame does not see); a point in two masks of one frame is a
   *boundary point* and is left out of every mask's evidence (it cannot happen with OV-MAP's
   lifts, where a point falls in one pixel or one nearest pixel point).
2. **Each mask against each frame.** Of mask m's (non-boundary) points, the share frame j puts
   in some mask: m is *visible* in j when that share is at least ``visible_threshold`` or at
   least ``disappear_points`` points are in some mask (the release's hard-coded 500). A visible m
   is *contained* in j when one of j's masks holds more than ``contained_threshold`` of those
   labelled points; m then observes j (``visible_frame[m, j]``) and that mask contains m
   (``contained_mask[m, that mask]``). A visible m that no mask of j contains is split there.
3. **Under-segmented masks.** A mask split in more than ``undersegment_threshold`` of the frames
   it is visible in (or visible in none) is under-segmented: it is no node, and its evidence is
   undone — the masks it contains no longer observe its frame, and it contains nothing.
4. **Iterative clustering.** Observer-count thresholds are the 95th, 90th, ..., 0th percentiles
   of the positive entries of ``visible_frame · visible_frameᵀ`` (over all masks, its diagonal
   included), a percentile under 50 stopping at the first value <= 1, higher ones clamped up to
   1. For each threshold in turn, two nodes are joined when the frames observing both number at
   least the threshold and the share of them in which one mask contains both (``contained_mask ·
   contained_maskᵀ`` over ``visible_frame · visible_frameᵀ``, the view consensus rate) is at
   least ``consensus_threshold``; the connected components become the next nodes (their
   ``visible_frame`` and ``contained_mask`` the OR of their members').
5. **Groups.** Each final node becomes one group: the union of its masks' points, each point's
   vote the number of its masks holding it; its best view the highest-scored member's (eq. 5,
   ``BestView.better``: the earlier on a tie), its support the members' masks and confidences
   added. Under-segmented masks are in no group.

Departures from the release (``docs/fidelity.md``): the masks are OV-MAP's lifted masks (its
depth test) rather than MaskClustering's back-projection with a ball query; the clusters go on to
OV-MAP's refinement, superpoint voting and post-processing instead of MaskClustering's point
filter and DBSCAN; the view consensus rate is evaluated only on node pairs that some mask
contains both of (elsewhere it is 0, below any threshold), which gives the same graph. Beyond the
release, ``merge.evidence=superpoint`` runs steps 1–3 on each mask's ``superpoint_evidence``
(its points in superpoints it holds the most of in its frame) rather than on all its points.

Memory: every frame's lifted masks are held until the end (not the tree's O(log T) nodes), plus
(M, T) observations and the sparse (M, M) containment of the M masks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.groups import BestView, Groups, check_groups, fold_entries, groups_nbytes
from ovmap.utils.params import Fraction, Int, Share, check, checked, choices


class MaskObservations(NamedTuple):
    """What the M masks of a scene tell about each other (steps 1–3 of the module doc).

    Attributes:
        frame: (M,) int64 frame (position in the input) of each mask.
        visible_frame: (M, T) bool frames each mask is visible and contained in (after the
            under-segmented masks' evidence is undone).
        contained_mask: (M, M) scipy CSR bool, [m, k] = mask k contains mask m.
        undersegmented: (M,) bool masks that are no node.
    """

    frame: np.ndarray
    visible_frame: np.ndarray
    contained_mask: sp.csr_matrix
    undersegmented: np.ndarray


VISIBLE_THRESHOLD = 0.3
"""The release's share of a mask's points a frame must label to see it."""
CONTAINED_THRESHOLD = 0.8
"""The release's share of those one mask must hold to contain it."""
UNDERSEGMENT_THRESHOLD = 0.3
"""The release's share of its visible frames in which a mask may be split."""
CONSENSUS_THRESHOLD = 0.9
"""The release's view consensus rate that joins two nodes."""
DISAPPEAR_POINTS = 500
"""The release's hard-coded point count that makes a frame see a mask whatever the share."""

Evidence = Literal["all", "superpoint"]
EVIDENCE = choices(Evidence)
"""``merge.evidence`` options: which of a mask's points its observations read."""


@checked("merge")
def check_consensus_args(
    visible_threshold: Fraction = VISIBLE_THRESHOLD,
    contained_threshold: Fraction = CONTAINED_THRESHOLD,
    undersegment_threshold: Fraction = UNDERSEGMENT_THRESHOLD,
    consensus_threshold: Share = CONSENSUS_THRESHOLD,
    disappear_points: Int = DISAPPEAR_POINTS,
) -> tuple[float, float, float, float, int]:
    """Validates the clustering's settings (``InputError`` naming the ``merge.`` option);
    returns them in ``consensus_merge``'s order.

    Example:
        >>> check_consensus_args()
        (0.3, 0.8, 0.3, 0.9, 500)
    """
    return (
        float(visible_threshold),
        float(contained_threshold),
        float(undersegment_threshold),
        float(consensus_threshold),
        disappear_points,
    )


def check_evidence(evidence: str) -> str:
    """``evidence`` if it is one of ``EVIDENCE``; else an ``InputError`` naming the option."""
    return check("merge.evidence", Evidence, evidence)


def observe_masks(
    frames: Sequence[Groups],
    visible_threshold: float = VISIBLE_THRESHOLD,
    contained_threshold: float = CONTAINED_THRESHOLD,
    undersegment_threshold: float = UNDERSEGMENT_THRESHOLD,
    disappear_points: int = DISAPPEAR_POINTS,
) -> MaskObservations:
    """Steps 1–3: every mask's visible frames, the masks containing it, and whether it is
    under-segmented.

    Args:
        frames: T canonical ``Groups``, one per frame in order (a frame's groups are its masks).
        visible_threshold: share of a mask's points a frame must label to see it.
        contained_threshold: share of those a single mask must hold to contain it (>).
        undersegment_threshold: share of its visible frames in which a mask may be split (>).
        disappear_points: a frame labelling at least this many of a mask's points sees it too.

    Example:
        >>> t = torch.tensor
        >>> one = lambda p, g: Groups(t(p), t(g), torch.ones(len(p), dtype=torch.long),
        ...                           BestView(torch.ones(max(g) + 1), t([0] * (max(g) + 1)),
        ...                                    t(list(range(1, max(g) + 2)))))
        >>> obs = observe_masks([one([0, 1, 2, 3], [0, 0, 1, 1]), one([0, 1, 2, 3], [0, 0, 0, 0])],
        ...                     disappear_points=10**9)
        >>> obs.undersegmented.tolist()  # the second frame's mask holds both of the first's
        [False, False, True]
    """
    visible_threshold, contained_threshold, undersegment_threshold, _, disappear_points = (
        check_consensus_args(
            visible_threshold,
            contained_threshold,
            undersegment_threshold,
            CONSENSUS_THRESHOLD,
            disappear_points,
        )
    )
    for i, f in enumerate(frames):
        check_groups(f, f"frames[{i}]")
    num_frames = len(frames)
    pts_l, mask_l, frame_l = [], [], []
    offset = 0
    for t, f in enumerate(frames):
        if f.num_groups == 0:
            continue
        pts_l.append(f.point_idx.cpu().numpy())
        mask_l.append(f.group_idx.cpu().numpy() + offset)
        frame_l.append(np.full(f.num_groups, t, dtype=np.int64))
        offset += f.num_groups
    m = offset
    empty = np.zeros(0, dtype=np.int64)
    if m == 0:
        return MaskObservations(
            empty, np.zeros((0, num_frames), bool), sp.csr_matrix((0, 0), dtype=bool), empty > 0
        )
    pts, mask = np.concatenate(pts_l), np.concatenate(mask_l)  # (E,) entries, sorted by mask
    frame = np.concatenate(frame_l)
    num_points = int(pts.max()) + 1
    # Step 1: frame t's entries are one run (masks are numbered in frame order); a point in two
    # masks of a frame is a boundary point. Labels are made one frame at a time (below).
    cut = np.searchsorted(frame[mask], np.arange(num_frames + 1))
    boundary = np.zeros(num_points, dtype=bool)
    for t in range(num_frames):
        boundary |= np.bincount(pts[cut[t] : cut[t + 1]], minlength=num_points) > 1
    valid = ~boundary[pts]
    pts_v, mask_v = pts[valid], mask[valid]
    total = np.bincount(mask_v, minlength=m)  # (M,) valid points of each mask
    # Step 2: each mask against each frame.
    visible_frame = np.zeros((m, num_frames), dtype=bool)
    visible_num = np.zeros(m, dtype=np.int64)
    split_num = np.zeros(m, dtype=np.int64)
    rows, cols = [], []
    labels = np.zeros(num_points, dtype=np.int64)  # frame t's: mask id + 1, 0 = none
    for t in range(num_frames):
        labels[:] = 0
        labels[pts[cut[t] : cut[t + 1]]] = mask[cut[t] : cut[t + 1]] + 1
        lab = labels[pts_v]  # (E_v,) the frame-t mask of each entry's point (boundary ones unread)
        hit = lab > 0
        labelled = np.bincount(mask_v[hit], minlength=m)  # (M,)
        seen = (labelled > 0) & (
            (labelled >= visible_threshold * total) | (labelled >= disappear_points)
        )
        key = mask_v[hit] * (m + 1) + lab[hit]
        uniq, count = np.unique(key, return_counts=True)
        owner, by = uniq // (m + 1), uniq % (m + 1) - 1  # (mask, the frame-t mask holding some)
        # the frame-t mask holding most of each mask (ties: the lowest id, as np.argmax)
        order = np.lexsort((by, -count, owner))
        first = np.ones(order.size, dtype=bool)
        first[1:] = owner[order][1:] != owner[order][:-1]
        top_owner, top_by, top_count = owner[order][first], by[order][first], count[order][first]
        best_count = np.zeros(m, dtype=np.int64)
        best_by = np.full(m, -1, dtype=np.int64)
        best_count[top_owner], best_by[top_owner] = top_count, top_by
        contained = seen & (best_count > contained_threshold * labelled)
        visible_num += seen
        split_num += seen & ~contained
        visible_frame[contained, t] = True
        rows.append(np.nonzero(contained)[0])
        cols.append(best_by[contained])
    r, c = np.concatenate(rows), np.concatenate(cols)
    contained_mask = sp.csr_matrix((np.ones(r.size, dtype=bool), (r, c)), shape=(m, m))
    # Step 3: under-segmented masks, and their evidence undone.
    under = (visible_num == 0) | (split_num > undersegment_threshold * visible_num)
    under_ids = np.nonzero(under)[0]
    if under_ids.size:
        by_under = contained_mask[:, under_ids].tocoo()  # (contained mask, under-seg column)
        visible_frame[by_under.row, frame[under_ids[by_under.col]]] = False
        keep = np.ones(m, dtype=bool)
        keep[under_ids] = False
        coo = contained_mask.tocoo()
        k = keep[coo.col]
        contained_mask = sp.csr_matrix(
            (coo.data[k], (coo.row[k], coo.col[k])), shape=(m, m), dtype=bool
        )
    return MaskObservations(frame, visible_frame, contained_mask, under)


def superpoint_evidence(frames: Sequence[Groups], superpoint: Tensor) -> list[Groups]:
    """Each frame's masks cut to the points that count as their evidence under
    ``merge.evidence=superpoint`` (not in the release, ``docs/fidelity.md``).

    OV-MAP's lift keeps every scene point that projects into a mask within its depth tolerance,
    so a thin object's mask also takes the points of the surface it touches (a book's mask, a
    strip of its shelf board): the release's containment test then finds the mask split in
    other views and drops it as under-segmented. Here a mask's points count in a superpoint only
    when the mask holds the most of that frame's labelled points in it (ties: the lowest mask),
    so the strip, a minority of the board's superpoint, is no evidence; a mask that holds the
    most of no superpoint keeps all its points. Only the observations (steps 1–3) read the cut
    masks: the groups are made of the masks' every point.

    Args:
        frames: T canonical ``Groups``, one per frame.
        superpoint: (N,) int64 superpoint of each scene point (every point index of the frames
            below N).

    Returns:
        T canonical ``Groups`` (each a subset of its frame's entries, every mask kept).

    Example:
        >>> t = torch.tensor
        >>> f = Groups(t([0, 1, 2, 3, 4, 5]), t([0, 0, 0, 1, 1, 1]), torch.ones(6, dtype=torch.long),
        ...            BestView(torch.ones(2), t([0, 0]), t([1, 2])))
        >>> cut = superpoint_evidence([f], t([0, 0, 1, 1, 1, 1]))[0]  # mask 0 spills onto sp 1
        >>> cut.point_idx.tolist(), cut.group_idx.tolist()
        ([0, 1, 3, 4, 5], [0, 0, 1, 1, 1])
    """
    sp_np = superpoint.cpu().numpy().astype(np.int64)
    out: list[Groups] = []
    for i, f in enumerate(frames):
        if f.num_groups == 0:
            out.append(f)
            continue
        pts = f.point_idx.cpu().numpy()
        if pts.max() >= sp_np.size:
            raise InputError(
                f"frames[{i}] holds point {int(pts.max())} but the superpoints cover "
                f"{sp_np.size} points"
            )
        grp = f.group_idx.cpu().numpy()
        seg = sp_np[pts]
        key = seg * f.num_groups + grp  # (superpoint, mask) pairs of the frame
        uniq, inv, count = np.unique(key, return_inverse=True, return_counts=True)
        u_seg, u_grp = uniq // f.num_groups, uniq % f.num_groups
        order = np.lexsort((u_grp, -count, u_seg))  # per superpoint: most points, lowest mask
        first = np.ones(order.size, dtype=bool)
        first[1:] = u_seg[order][1:] != u_seg[order][:-1]
        winner = np.zeros(uniq.size, dtype=bool)
        winner[order[first]] = True
        keep = winner[inv.ravel()]
        keep |= ~(np.bincount(grp[keep], minlength=f.num_groups) > 0)[grp]
        k = torch.from_numpy(keep).to(f.point_idx.device)
        out.append(f._replace(point_idx=f.point_idx[k], group_idx=f.group_idx[k], votes=f.votes[k]))
    return out


def observer_thresholds(visible_frame: np.ndarray) -> list[float]:
    """Step 4's thresholds: percentiles 95, 90, ..., 0 of the positive observer counts
    (``visible_frame · visible_frameᵀ``, diagonal included).

    Example:
        >>> observer_thresholds(np.ones((2, 3), dtype=bool))[:2]
        [3.0, 3.0]
    """
    vf = sp.csr_matrix(visible_frame.astype(np.float32))
    counts = (vf @ vf.T).data
    counts = counts[counts > 0]
    out: list[float] = []
    if counts.size == 0:
        return out
    for pct in range(95, -5, -5):
        value = float(np.percentile(counts, pct))
        if value <= 1:
            if pct < 50:
                break
            value = 1.0
        out.append(value)
    return out


def cluster_masks(
    obs: MaskObservations, consensus_threshold: float = CONSENSUS_THRESHOLD
) -> list[np.ndarray]:
    """Step 4: the nodes (lists of mask ids, each sorted) after every threshold's pass, in the
    order of their smallest mask."""
    consensus_threshold = float(check("merge.consensus_threshold", Share, consensus_threshold))
    nodes = np.nonzero(~obs.undersegmented)[0]
    members = [np.array([i]) for i in nodes]
    vf = sp.csr_matrix(obs.visible_frame[nodes].astype(np.float32))
    cm = obs.contained_mask[nodes].astype(np.float32)
    for threshold in observer_thresholds(obs.visible_frame):
        n = len(members)
        if n < 2:
            break
        support = (cm @ cm.T).tocoo()  # pairs some mask contains both of
        i, j = support.row, support.col
        off = i < j
        i, j, s = i[off], j[off], support.data[off]
        observers = np.asarray(vf[i].multiply(vf[j]).sum(1)).ravel()
        join = (observers >= threshold) & (s >= consensus_threshold * (observers + 1e-7))
        graph = sp.csr_matrix((np.ones(int(join.sum())), (i[join], j[join])), shape=(n, n))
        num, comp = connected_components(graph, directed=False)
        if num == n:
            continue
        # renumber components by their first node, so the order follows the masks
        first = np.full(num, n, dtype=np.int64)
        np.minimum.at(first, comp, np.arange(n))
        rank = np.empty(num, dtype=np.int64)
        rank[np.argsort(first)] = np.arange(num)
        comp = rank[comp]
        grouped: list[list[np.ndarray]] = [[] for _ in range(num)]
        for node, k in enumerate(comp):
            grouped[k].append(members[node])
        members = [np.sort(np.concatenate(g)) for g in grouped]
        fold = sp.csr_matrix((np.ones(n, dtype=np.float32), (comp, np.arange(n))), shape=(num, n))
        vf = (fold @ vf).astype(bool).astype(np.float32)
        cm = (fold @ cm).astype(bool).astype(np.float32)
    return members


def consensus_merge(
    frames: Sequence[Groups],
    visible_threshold: float = VISIBLE_THRESHOLD,
    contained_threshold: float = CONTAINED_THRESHOLD,
    undersegment_threshold: float = UNDERSEGMENT_THRESHOLD,
    consensus_threshold: float = CONSENSUS_THRESHOLD,
    disappear_points: int = DISAPPEAR_POINTS,
    evidence_superpoint: Tensor | None = None,
) -> Groups:
    """The scene's groups by view consensus (steps 1–5 of the module doc).

    Args:
        frames: T canonical ``Groups``, one per frame in order, on one device.
        visible_threshold, contained_threshold, undersegment_threshold, disappear_points: see
            ``observe_masks`` (MaskClustering's ScanNet settings 0.3, 0.8, 0.3 and 500).
        consensus_threshold: view consensus rate that joins two nodes (0.9).
        evidence_superpoint: (N,) superpoint of each scene point: the observations read each
            mask's ``superpoint_evidence`` instead of all its points (``merge.evidence=
            superpoint``); None = all its points (the release).

    Returns:
        Canonical ``Groups`` on the frames' device.

    Example:
        >>> t = torch.tensor
        >>> def frame(p, g, f):
        ...     k = max(g) + 1
        ...     return Groups(t(p), t(g), torch.ones(len(p), dtype=torch.long),
        ...                   BestView(torch.ones(k), t([f] * k), t(list(range(1, k + 1))),
        ...                            torch.ones(k, dtype=torch.long), torch.ones(k)))
        >>> views = [frame([0, 1, 2, 3], [0, 0, 1, 1], f) for f in range(3)]
        >>> out = consensus_merge(views, disappear_points=10**9)
        >>> out.num_groups, out.votes.tolist(), out.best.masks.tolist()
        (2, [3, 3, 3, 3], [3, 3])
    """
    evidence = (
        frames if evidence_superpoint is None else superpoint_evidence(frames, evidence_superpoint)
    )
    obs = observe_masks(
        evidence, visible_threshold, contained_threshold, undersegment_threshold, disappear_points
    )
    members = cluster_masks(obs, consensus_threshold)
    device = frames[0].point_idx.device if len(frames) else torch.device("cpu")
    if not members:
        z = torch.zeros(0, dtype=torch.int64, device=device)
        return Groups(z, z, z, BestView.empty(device))
    leaves = [f for f in frames if f.num_groups]
    pts = torch.cat([f.point_idx.cpu() for f in leaves])
    mask_offsets = np.cumsum([0] + [f.num_groups for f in leaves])
    mask = torch.cat(
        [f.group_idx.cpu() + int(o) for f, o in zip(leaves, mask_offsets[:-1], strict=True)]
    )
    votes = torch.cat([f.votes.cpu() for f in leaves])
    best = BestView.cat([f.best.to("cpu") for f in leaves])
    group_of = torch.full((int(mask_offsets[-1]),), -1, dtype=torch.int64)
    for k, ms in enumerate(members):
        group_of[torch.from_numpy(ms)] = k
    keep = group_of[mask] >= 0
    point, group, vote = fold_entries(pts[keep], group_of[mask[keep]], votes[keep])
    # best view: the highest-scored member (the earliest on a tie); support added up
    winner = torch.tensor([int(ms[int(np.argmax(best.score[ms].numpy()))]) for ms in members])
    chosen = best.take(winner)
    if best.has_support:
        owner = group_of.clamp_min(0)
        used = group_of >= 0
        k = len(members)
        masks = torch.zeros(k, dtype=torch.int64).index_add_(0, owner[used], best.masks[used])
        conf = torch.zeros(k, dtype=torch.float32).index_add_(
            0, owner[used], best.confidence[used].to(torch.float32)
        )
        chosen = chosen._replace(masks=masks, confidence=conf)
    return Groups(point.to(device), group.to(device), vote.to(device), chosen.to(device))


class ConsensusMerger:
    """Streaming front of ``consensus_merge`` with ``TreeMerger``'s interface (the pipelines
    push each frame's groups, then ``finish``; live mapping asks ``current`` at each snapshot,
    which re-clusters every frame pushed so far).

    Args:
        visible_threshold, contained_threshold, undersegment_threshold, consensus_threshold,
        disappear_points: see ``consensus_merge``.
        skip_empty: frames without groups are left out (as ``TreeMerger``'s); they change
            nothing here either way but the frame count.
        evidence: ``all`` (each mask's every point, the release) or ``superpoint`` (its
            ``superpoint_evidence``: ``current`` and ``finish`` then need the superpoints).
    """

    def __init__(
        self,
        visible_threshold: float = VISIBLE_THRESHOLD,
        contained_threshold: float = CONTAINED_THRESHOLD,
        undersegment_threshold: float = UNDERSEGMENT_THRESHOLD,
        consensus_threshold: float = CONSENSUS_THRESHOLD,
        disappear_points: int = DISAPPEAR_POINTS,
        skip_empty: bool = False,
        evidence: str = "all",
    ):
        self.evidence = check_evidence(evidence)
        self.args = check_consensus_args(
            visible_threshold,
            contained_threshold,
            undersegment_threshold,
            consensus_threshold,
            disappear_points,
        )
        self.skip_empty = bool(skip_empty)
        self.num_frames = 0
        self._frames: list[Groups] = []

    @property
    def num_nodes(self) -> int:
        """Frames held (all of them: the clustering needs every view)."""
        return len(self._frames)

    def push(self, groups: Groups) -> None:
        """Adds the next frame's canonical groups."""
        check_groups(groups, f"frame {self.num_frames}")
        self.num_frames += 1
        if self.skip_empty and groups.num_groups == 0:
            return
        self._frames.append(groups)

    def nbytes(self) -> int:
        """Bytes of the tensors the held frames keep."""
        return groups_nbytes(self._frames)

    def best_frames(self) -> Tensor:
        """(B,) int64 frames of every held mask: any of them can still be a best view."""
        if not self._frames:
            return torch.zeros(0, dtype=torch.int64)
        return torch.cat([g.best.frame.long().cpu() for g in self._frames])

    def current(self, superpoint: Tensor | None = None) -> Groups:
        """``consensus_merge`` of the frames pushed so far.

        Args:
            superpoint: (N,) superpoint of each scene point; needed with
                ``evidence="superpoint"``, unread otherwise.
        """
        if self.num_frames == 0:
            raise InputError("ConsensusMerger: no frame was pushed")
        if self.evidence == "superpoint" and superpoint is None:
            raise InputError(
                "merge.evidence=superpoint reads the scene's superpoints, but none were given"
            )
        if not self._frames:
            z = torch.zeros(0, dtype=torch.int64)
            return Groups(z, z, z, BestView.empty())
        sp = superpoint if self.evidence == "superpoint" else None
        return consensus_merge(self._frames, *self.args, evidence_superpoint=sp)

    def finish(self, superpoint: Tensor | None = None) -> Groups:
        """The scene's groups (``superpoint`` as ``current``'s); resets the merger."""
        out = self.current(superpoint)
        self._frames = []
        self.num_frames = 0
        return out
