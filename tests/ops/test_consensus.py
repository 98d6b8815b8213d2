"""ovmap.ops.consensus: MaskClustering's view-consensus clustering on OV-MAP's lifted masks.

``test_matches_a_loop_written_from_the_release`` checks the vectorised op against a per-mask,
per-frame loop written here from reading the released ``graph/construction.py`` and
``graph/iterative_clustering.py`` (dense matrices, as the release): that shows consistency with
our reading of the release, not fidelity to the release run on the same inputs (its code needs
CUDA and CropFormer masks).
"""

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components

from ovmap.errors import InputError
from ovmap.ops.consensus import (
    ConsensusMerger,
    cluster_masks,
    consensus_merge,
    observe_masks,
    observer_thresholds,
    superpoint_evidence,
)
from ovmap.ops.groups import BestView, Groups, check_groups, fold_entries
from ovmap.stages import ConsensusMergeStage
from tests.ops.tree_oracle import merge_tree


def _frame(masks: list[list[int]], frame: int, scores=None) -> Groups:
    """One frame's groups: mask i holds the points masks[i]."""
    pts = torch.tensor([p for m in masks for p in m], dtype=torch.int64)
    grp = torch.tensor([i for i, m in enumerate(masks) for _ in m], dtype=torch.int64)
    pts, grp, votes = fold_entries(pts, grp, torch.ones_like(pts))
    k = len(masks)
    score = torch.tensor(scores if scores is not None else [float(len(m)) for m in masks])
    best = BestView(
        score.float(),
        torch.full((k,), frame, dtype=torch.int64),
        torch.arange(1, k + 1),
        torch.ones(k, dtype=torch.int64),
        torch.full((k,), 0.9),
    )
    return Groups(pts, grp, votes, best)


A, B = list(range(0, 10)), list(range(10, 20))


def test_an_under_segmented_mask_is_dropped_where_the_tree_merges_it():
    frames = [_frame([A, B], t) for t in range(6)] + [_frame([A + B], 6)]
    obs = observe_masks(frames, disappear_points=10**9)
    assert obs.undersegmented.tolist() == [False] * 12 + [True]
    out = consensus_merge(frames, disappear_points=10**9)
    check_groups(out)
    assert out.num_groups == 2
    sets = [set(out.point_idx[out.group_idx == g].tolist()) for g in range(2)]
    assert sets == [set(A), set(B)] and out.votes.tolist() == [6] * 20
    assert out.best.masks.tolist() == [6, 6] and out.best.frame.tolist() == [0, 0]
    # OV-MAP's tree joins the A+B mask to one of them (OR 0.5 > 0.3): that group holds B too
    tree = merge_tree(frames)
    assert max(len(set(tree.point_idx[tree.group_idx == g].tolist())) for g in range(2)) == 20


def test_masks_seen_only_in_part_still_cluster_by_consensus():
    # A seen whole in frames 0-2 and only its first half in frames 3-5: all one object
    frames = [_frame([A], t) for t in range(3)] + [_frame([A[:5]], t) for t in range(3, 6)]
    out = consensus_merge(frames, disappear_points=10**9)
    assert out.num_groups == 1 and out.best.masks.tolist() == [6]
    assert out.votes.tolist() == [6] * 5 + [3] * 5


def test_a_point_in_two_masks_of_a_frame_is_a_boundary_point_left_out_of_the_evidence():
    # frame 1's two masks share point 9: it is left out of every mask's counts, so A's second
    # mask still holds all of A's other points in frame 1
    frames = [_frame([A, B], 0), _frame([A, [9, *B]], 1)]
    obs = observe_masks(frames, contained_threshold=0.99, disappear_points=10**9)
    assert not obs.undersegmented.any()
    assert obs.visible_frame.all()


def _spilled_frames() -> list[Groups]:
    """A thin object T (points 0-9, superpoint 0) on a board (10-59, superpoint 1): in frames 0-1
    T's mask spills onto 3 board points (the lift's depth test takes them) beside the board's
    mask of the rest; frames 2-3 mask both cleanly, frame 4 sees T alone."""
    t_obj, board = list(range(10)), list(range(10, 60))
    return [
        *[_frame([[*t_obj, 10, 11, 12], board[3:]], t) for t in range(2)],
        *[_frame([t_obj, board], t) for t in range(2, 4)],
        _frame([t_obj], 4),
    ]


SPILL_SUPERPOINTS = torch.tensor([0] * 10 + [1] * 50)


def test_superpoint_evidence_keeps_the_points_of_superpoints_a_mask_holds_most_of():
    frames = _spilled_frames()
    cut = superpoint_evidence(frames, SPILL_SUPERPOINTS)
    for f in cut:
        check_groups(f)
    # frames 0-1: the board mask holds 47 of superpoint 1's 50 labelled points: T's 3 are cut
    assert cut[0].point_idx[cut[0].group_idx == 0].tolist() == list(range(10))
    assert cut[0].point_idx[cut[0].group_idx == 1].tolist() == list(range(13, 60))
    assert all(torch.equal(c.point_idx, f.point_idx) for c, f in zip(cut[2:], frames[2:]))
    # a mask holding 3 of a superpoint's 5 labelled points keeps them (the other, holding the
    # most of no superpoint, keeps its 2); holding 2 of 5 it loses them; a mask holding the
    # most of no superpoint keeps all its points
    major = _frame([[*range(10), 10, 11, 12], [13, 14]], 0)
    assert torch.equal(
        superpoint_evidence([major], SPILL_SUPERPOINTS)[0].point_idx, major.point_idx
    )
    minority = _frame([[*range(10), 10, 11], [12, 13, 14]], 0)
    cut_m = superpoint_evidence([minority], SPILL_SUPERPOINTS)[0]
    assert cut_m.point_idx[cut_m.group_idx == 0].tolist() == list(range(10))
    lost = _frame([[10, 11], [12, 13, 14]], 0)
    cut_l = superpoint_evidence([lost], SPILL_SUPERPOINTS)[0]
    assert cut_l.point_idx[cut_l.group_idx == 0].tolist() == [10, 11]
    with pytest.raises(
        InputError, match=r"frames\[0\] holds point 59 but the superpoints cover 10 points"
    ):
        superpoint_evidence(frames, SPILL_SUPERPOINTS[:10])


def test_superpoint_evidence_keeps_a_spilled_thin_mask_the_release_drops():
    frames = _spilled_frames()
    # the release's evidence: frames 2-3 hold 10 of a spilled mask's 13 points in T's mask
    # (< 0.8), so it is split in 2 of its 4 views (> 0.3) and dropped as under-segmented
    obs = observe_masks(frames, disappear_points=10**9)
    assert obs.undersegmented.tolist() == [
        True,
        False,
        True,
        False,
        False,
        False,
        False,
        False,
        False,
    ]
    # on the superpoint evidence the spilled masks are T's points only: none is dropped, and
    # T's five masks make one group
    cut = superpoint_evidence(frames, SPILL_SUPERPOINTS)
    assert not observe_masks(cut, disappear_points=10**9).undersegmented.any()
    out = consensus_merge(frames, disappear_points=10**9, evidence_superpoint=SPILL_SUPERPOINTS)
    check_groups(out)
    sets = [set(out.point_idx[out.group_idx == g].tolist()) for g in range(out.num_groups)]
    assert sets == [set(range(13)), set(range(10, 60))]
    assert out.best.masks.tolist() == [5, 4]
    # the groups keep every point of their masks: the spill, in T's group from frames 0-1
    assert out.votes[(out.group_idx == 0) & (out.point_idx >= 10)].tolist() == [2, 2, 2]
    merger = ConsensusMerger(disappear_points=10**9, evidence="superpoint")
    for f in frames:
        merger.push(f)
    with pytest.raises(InputError, match=r"merge\.evidence=superpoint reads the scene"):
        merger.current()
    assert torch.equal(merger.finish(SPILL_SUPERPOINTS).point_idx, out.point_idx)
    stage = ConsensusMergeStage(disappear_points=10**9, evidence="superpoint")
    assert torch.equal(stage(frames, superpoint=SPILL_SUPERPOINTS).point_idx, out.point_idx)
    with pytest.raises(InputError, match=r"merge\.evidence must be one of all, superpoint"):
        ConsensusMergeStage(evidence="core")


def test_observer_thresholds_follow_the_release_percentiles():
    vf = np.zeros((3, 40), dtype=bool)
    vf[0, :30], vf[1, :20], vf[2, 35:] = True, True, True
    counts = np.array([30, 20, 20, 20, 5], dtype=float)  # positive entries of vf·vfᵀ
    expected = [float(np.percentile(counts, p)) for p in range(95, -5, -5)]
    assert observer_thresholds(vf) == pytest.approx(expected)
    assert observer_thresholds(np.zeros((2, 3), dtype=bool)) == []


def _release_loop(frames, vis_t=0.3, cont_t=0.8, under_t=0.3, cons_t=0.9, disappear=500):
    """The released algorithm as a plain loop over masks and frames (dense, like the release)."""
    t_num = len(frames)
    masks, frame_of = [], []
    for t, f in enumerate(frames):
        for g in range(f.num_groups):
            masks.append(set(f.point_idx[f.group_idx == g].tolist()))
            frame_of.append(t)
    m_num = len(masks)
    n = max(max(m) for m in masks) + 1
    pim = np.zeros((n, t_num), dtype=np.int64)
    boundary = set()
    for t in range(t_num):
        seen = set()
        for k in range(m_num):
            if frame_of[k] != t:
                continue
            boundary |= masks[k] & seen
            pim[list(masks[k]), t] = k + 1
            seen |= masks[k]
        for p in boundary:
            pim[p, t] = 0
    vf = np.zeros((m_num, t_num))
    cm = np.zeros((m_num, m_num))
    under = []
    for k in range(m_num):
        info = pim[sorted(masks[k] - boundary), :]
        split = visible = 0
        for t in np.nonzero(info.sum(0) > 0)[0]:
            count = np.bincount(info[:, t])
            invisible = count[0] / count.sum()
            if 1 - invisible < vis_t and count.sum() - count[0] < disappear:
                continue
            visible += 1
            count[0] = 0
            best = int(np.argmax(count))
            if count[best] / count.sum() > cont_t:
                vf[k, t] = 1
                cm[k, best - 1] = 1
            else:
                split += 1
        if visible == 0 or split / visible > under_t:
            under.append(k)
    for u in under:
        vf[np.nonzero(cm[:, u])[0], frame_of[u]] = 0
        cm[:, u] = 0
    obs_all = vf @ vf.T
    vals = obs_all.flatten()
    vals = vals[vals > 0]
    thresholds = []
    for pct in range(95, -5, -5):
        o = np.percentile(vals, pct)
        if o <= 1:
            if pct < 50:
                break
            o = 1
        thresholds.append(o)
    nodes = [[k] for k in range(m_num) if k not in under]
    nvf = np.array([vf[k[0]] for k in nodes])
    ncm = np.array([cm[k[0]] for k in nodes])
    for th in thresholds:
        observers = nvf @ nvf.T
        supporters = ncm @ ncm.T
        rate = supporters / (observers + 1e-7)
        adj = (rate >= cons_t) & ~((observers < th) | np.eye(len(nodes), dtype=bool))
        num, comp = connected_components(sp.csr_matrix(adj), directed=False)
        nodes = [[k for i in np.nonzero(comp == c)[0] for k in nodes[i]] for c in range(num)]
        nvf = np.array([(nvf[comp == c].sum(0) > 0) for c in range(num)], dtype=float)
        ncm = np.array([(ncm[comp == c].sum(0) > 0) for c in range(num)], dtype=float)
    return sorted(sorted(n) for n in nodes), sorted(under)


def _random_frames(seed: int, num_frames: int = 12) -> list[Groups]:
    """Three touching objects seen in random parts, sometimes merged, split or missed."""
    rng = np.random.default_rng(seed)
    objects = [list(range(0, 40)), list(range(40, 70)), list(range(70, 120))]
    frames = []
    for t in range(num_frames):
        masks = []
        for pts in objects:
            if rng.random() < 0.15:
                continue  # missed
            lo, hi = sorted(rng.integers(0, len(pts), 2))
            part = pts[: max(hi, 5)] if rng.random() < 0.5 else pts[lo:]
            masks.append(list(part))
        if len(masks) >= 2 and rng.random() < 0.3:  # under-segmentation
            masks = [masks[0] + masks[1], *masks[2:]]
        if masks and rng.random() < 0.2:  # over-segmentation
            half = len(masks[-1]) // 2
            masks = [*masks[:-1], masks[-1][:half], masks[-1][half:]]
        frames.append(_frame([sorted(set(m)) for m in masks if m], t))
    return frames


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("disappear", [500, 8])
def test_matches_a_loop_written_from_the_release(seed, disappear):
    frames = _random_frames(seed)
    nodes, under = _release_loop(frames, disappear=disappear)
    obs = observe_masks(frames, disappear_points=disappear)
    assert np.nonzero(obs.undersegmented)[0].tolist() == under
    ours = sorted(sorted(m.tolist()) for m in cluster_masks(obs))
    assert ours == nodes


def test_merger_streams_like_the_function_and_holds_every_frame():
    frames = _random_frames(1)
    merger = ConsensusMerger(disappear_points=20)
    for f in frames:
        merger.push(f)
    assert merger.num_nodes == len(frames) and merger.nbytes() > 0
    assert merger.best_frames().numel() == sum(f.num_groups for f in frames)
    current = merger.current()
    whole = consensus_merge(frames, disappear_points=20)
    for a, b in zip(current, whole, strict=True):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)
    assert torch.equal(merger.finish().point_idx, whole.point_idx)
    assert merger.num_frames == 0
    with pytest.raises(InputError, match="no frame was pushed"):
        merger.current()


def test_the_best_view_is_the_highest_scored_member_and_support_adds_up():
    frames = [_frame([A], 0, [3.0]), _frame([A], 1, [7.0]), _frame([A], 2, [7.0])]
    out = consensus_merge(frames, disappear_points=10**9)
    assert out.best.frame.tolist() == [1]  # the earlier of the two 7.0 views
    assert out.best.score.tolist() == [7.0] and out.best.masks.tolist() == [3]
    assert out.best.confidence.tolist() == pytest.approx([2.7])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"visible_threshold": 1.5}, "merge.visible_threshold must be in"),
        ({"consensus_threshold": 0.0}, "merge.consensus_threshold must be in"),
        ({"disappear_points": 2.5}, "merge.disappear_points must be an int"),
        ({"refine_voxel": -1.0}, "merge.refine_voxel must be > 0"),
    ],
)
def test_stage_refuses_bad_settings(kwargs, message):
    with pytest.raises(InputError, match=message):
        ConsensusMergeStage(**kwargs)


def test_stage_call_equals_streaming():
    frames = _random_frames(2)
    stage = ConsensusMergeStage(disappear_points=20)
    merger = stage.start()
    for f in frames:
        merger.push(f)
    streamed = stage.refine(merger.finish(), None)
    called = stage(frames)
    assert torch.equal(streamed.point_idx, called.point_idx)
    assert torch.equal(streamed.votes, called.votes)
    with pytest.raises(InputError, match="at least one frame"):
        stage([])


def test_ovmap_plus_consensus_maps_the_tiny_scene():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from ovmap.compare import scene_ap
    from ovmap.config import CONF_DIR, register_configs
    from ovmap.synthetic import make_synthetic_scene

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["experiment=ovmap_plus_consensus", "dataset.preset=tiny"])
    assert cfg.merge._target_.endswith("ConsensusMergeStage") and cfg.merge.evidence == "superpoint"
    assert cfg.score.method == "support_retention"
    scene = make_synthetic_scene("tiny", seed=0)
    pipeline = instantiate(cfg.pipeline)
    imap = pipeline.run(scene, instantiate(cfg.segmenter))
    assert imap.num_instances >= 8 and bool((imap.scores > 0).all())
    ap = scene_ap(imap.point_instance, scene.gt.instance_ids, imap.scores, scene.name)
    assert ap["ap50"] > 0.4  # noisy masks; the tree gives 0.62 on this scene
