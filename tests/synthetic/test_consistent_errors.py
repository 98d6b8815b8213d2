"""Tests of the simulated segmenter's view-consistent error model (``errors="consistent"``)."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import torch
from test_segmenter import make_frame

from ovmap.errors import InputError
from ovmap.synthetic import (
    SimulatedSegmenter,
    SyntheticFrameSource,
    make_synthetic_layout,
    make_synthetic_scene,
)
from ovmap.synthetic.objects import class_ids
from ovmap.synthetic.segmenter import _best_iou
from ovmap.synthetic.trajectory import look_pose


def granularity(out, ids: torch.Tensor, min_px: int = 30) -> dict[int, str]:
    """GT id → ``whole`` | ``split`` | ``merged`` | ``missed``, read from the masks' provenance
    (the segmenter's decision, before boundary noise), for instances of at least ``min_px``."""
    states = {}
    for g in torch.unique(ids).tolist():
        if g == 0 or int((ids == g).sum()) < min_px:
            continue
        src = out.source_ids == g
        if bool(((out.merged_ids == g) | (src & (out.merged_ids != 0))).any()):
            states[g] = "merged"
        elif bool((src & out.split).any()):
            states[g] = "split"
        else:
            states[g] = "whole" if bool(src.any()) else "missed"
    return states


def nudged(pose: torch.Tensor) -> torch.Tensor:
    """``pose`` turned 2° about +z and moved 3 cm: a view next to it."""
    a = math.radians(2.0)
    turn = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    out = pose.clone()
    out[:3, :3] = turn @ pose[:3, :3]
    out[:3, 3] += torch.tensor([0.03, -0.03, 0.0])
    return out


@pytest.fixture(scope="module")
def scenes():
    return {s: make_synthetic_scene("tiny", seed=s) for s in (0, 1)}


def nearby_agreement(scenes, errors: str) -> tuple[float, float]:
    """(agreement of all states, agreement where either view is not whole) of every object over
    the pairs (trajectory frame, the same frame nudged)."""
    every, erroneous = [], []
    for seed, scene in scenes.items():
        src = scene.frames
        near = SyntheticFrameSource(
            src.mesh,
            torch.stack([nudged(p) for p in src.poses()]),
            src.intrinsics()[0],
            src.image_size,
            src.artefacts,
            seed,
        )
        seg = SimulatedSegmenter(seed=seed, errors=errors)
        seg.prepare(scene)
        for i in range(len(src)):
            f, g = src[i], near.render(i)
            g.index = i + 1000  # another frame: its own per-frame draws
            a = granularity(seg.segment_with_truth(f), f.instance_ids)
            b = granularity(seg.segment_with_truth(g), g.instance_ids)
            for k in set(a) & set(b):
                every.append(a[k] == b[k])
                if (a[k], b[k]) != ("whole", "whole"):
                    erroneous.append(a[k] == b[k])
    return float(np.mean(every)), float(np.mean(erroneous))


def test_nearby_views_agree_far_more_than_iid(scenes):
    consistent, consistent_err = nearby_agreement(scenes, "consistent")
    iid, iid_err = nearby_agreement(scenes, "iid")
    assert consistent >= 0.9 and consistent_err >= 0.7, (consistent, consistent_err)
    assert iid <= consistent - 0.2 and iid_err <= 0.35, (iid, iid_err)


def test_opposite_views_can_flip(scenes):
    """Where one of two views of an object from directions >= 120° apart is not whole, the two
    disagree far more often than two views 2° apart do."""
    same_opposite = []
    for seed, scene in scenes.items():
        layout = make_synthetic_layout("tiny", seed)
        seg = SimulatedSegmenter(seed=seed, errors="consistent")
        seg.prepare(scene)
        src = scene.frames
        width, depth = layout.size[:2]
        for obj in layout.objects:
            if max(obj.spec.size) < 0.3:
                continue
            gt = class_ids()[obj.spec.name] * 1000 + obj.instance
            centre = obj.aabb.mean(0)
            az = np.radians(np.arange(0, 360, 30))
            pos = np.stack([centre[0] + np.cos(az), centre[1] + np.sin(az), np.full(12, 1.5)], 1)
            inside = (pos[:, 0] > 0.15) & (pos[:, 0] < width - 0.15)
            inside &= (pos[:, 1] > 0.15) & (pos[:, 1] < depth - 0.15)
            yaw = np.arctan2(centre[1] - pos[:, 1], centre[0] - pos[:, 0])
            pitch = np.arctan2(pos[:, 2] - centre[2], 1.0)
            poses = torch.from_numpy(look_pose(pos, yaw, pitch, np.zeros(12))).float()
            views = SyntheticFrameSource(
                src.mesh, poses, src.intrinsics()[0], src.image_size, src.artefacts, seed
            )
            state = {}
            for k in np.nonzero(inside)[0].tolist():
                frame = views.render(k)
                got = granularity(seg.segment_with_truth(frame), frame.instance_ids).get(gt)
                if got not in (None, "missed"):
                    state[k] = got
            for a in state:
                for b in state:
                    opposite = min(b - a, 12 - (b - a)) * 30 >= 120
                    if a < b and opposite and (state[a], state[b]) != ("whole", "whole"):
                        same_opposite.append(state[a] == state[b])
    # nearby views agree on >= 70 % of such pairs (test_nearby_views_agree_far_more_than_iid)
    assert len(same_opposite) >= 10 and sum(not s for s in same_opposite) >= 5
    assert np.mean(same_opposite) <= 0.7, np.mean(same_opposite)


def masks_hash(seg: SimulatedSegmenter, scene, frames=(0, 5, 11)) -> str:
    digest = hashlib.sha256()
    for i in frames:
        masks = seg(scene.frames[i])
        digest.update(masks.labels.numpy().tobytes())
        digest.update(masks.scores.numpy().tobytes())
    return digest.hexdigest()


def test_deterministic_by_seed(scenes):
    scene = scenes[0]
    runs = []
    for seed in (0, 0, 1):
        seg = SimulatedSegmenter(seed=seed, errors="consistent")
        seg.prepare(scene)
        runs.append(masks_hash(seg, scene))
    assert runs[0] == runs[1] != runs[2]
    seg = SimulatedSegmenter(errors="consistent")
    seg.prepare(scene)
    forward = [seg(scene.frames[i]).labels for i in (3, 4)]
    backward = [seg(scene.frames[i]).labels for i in (4, 3)][::-1]
    assert all(torch.equal(a, b) for a, b in zip(forward, backward))  # order-free


def test_small_objects_are_missed_more_often(scenes):
    small, large = [], []
    for seed, scene in scenes.items():
        seg = SimulatedSegmenter(seed=seed, errors="consistent")
        seg.prepare(scene)
        for i in range(len(scene.frames)):
            frame = scene.frames[i]
            ids = frame.instance_ids
            for g, state in granularity(seg.segment_with_truth(frame), ids, 10).items():
                frac = int((ids == g).sum()) / ids.numel()
                if frac < 0.003:
                    small.append(state == "missed")
                elif frac > 0.03:
                    large.append(state == "missed")
    assert len(small) >= 20 and len(large) >= 100
    assert np.mean(small) >= 0.25 and np.mean(large) <= 0.02, (np.mean(small), np.mean(large))


def test_scores_correlate_with_iou_within_the_stated_band(scenes):
    """docs/simulated-masks.md: Pearson r of score and IoU with the best object about 0.6."""
    ious, scores = [], []
    for seed, scene in scenes.items():
        seg = SimulatedSegmenter(seed=seed, errors="consistent")
        seg.prepare(scene)
        for i in range(len(scene.frames)):
            frame = scene.frames[i]
            masks = seg(frame)
            ids = frame.instance_ids
            uniq, inverse = torch.unique(ids, return_inverse=True)
            inst_index = torch.where(uniq[inverse] > 0, inverse, -1)
            areas = torch.bincount(inverse.flatten(), minlength=uniq.numel())
            binary = masks.labels[None] == torch.arange(1, masks.num_masks + 1).view(-1, 1, 1)
            ious += _best_iou(binary, inst_index, areas).tolist()
            scores += masks.scores.tolist()
    r = float(np.corrcoef(ious, scores)[0, 1])
    assert len(ious) >= 200
    assert 0.45 <= r <= 0.8, r


def test_noise_zero_gives_perfect_masks(scenes):
    scene = scenes[0]
    seg = SimulatedSegmenter(noise=0.0, errors="consistent")
    seg.prepare(scene)
    for i in (0, 7):
        frame = scene.frames[i]
        out = seg.segment_with_truth(frame)
        assert torch.all(out.masks.scores == 1.0)
        ids = frame.instance_ids
        big = [g for g in torch.unique(ids).tolist() if g and int((ids == g).sum()) >= 10]
        assert sorted(out.source_ids.tolist()) == sorted(big)
        for m, g in enumerate(out.source_ids.tolist(), start=1):
            assert torch.equal(out.masks.labels == m, ids == g)


def test_iid_output_unchanged():
    """Masks of frames built in code, hashed before the consistent model existed."""
    digest = hashlib.sha256()
    for seed in (0, 3):
        seg = SimulatedSegmenter(
            seed=seed, min_area=4, spurious_rate=2.0, under_prob=0.5, over_prob=0.5
        )
        for i in range(8):
            out = seg.segment_with_truth(make_frame(i))
            for t in (out.masks.labels, out.masks.scores, out.source_ids, out.merged_ids):
                digest.update(t.numpy().tobytes())
            for t in (out.split, out.boundary_px):
                digest.update(t.numpy().tobytes())
    assert digest.hexdigest() == IID_HASH


IID_HASH = "a0f686d96401ffce30714e27fd6785c1f34cff4d910601d7064a5d28e889c240"


def test_consistent_needs_a_prepared_synthetic_scene(scenes):
    seg = SimulatedSegmenter(errors="consistent")
    with pytest.raises(InputError, match="prepare"):
        seg(scenes[0].frames[0])
    scene = scenes[0]
    foreign = type(scene)(
        name="elsewhere",
        points=scene.points,
        colors=scene.colors,
        faces=scene.faces,
        frames=scene.frames,
        gt=scene.gt,
        meta={},
    )
    with pytest.raises(InputError, match="synthetic scene"):
        seg.prepare(foreign)
    with pytest.raises(InputError, match="errors must be"):
        SimulatedSegmenter(errors="sometimes")


def test_each_model_has_its_own_per_frame_rates():
    """``None`` (the config's ``null``) takes the model's own rates; a given rate wins."""
    iid, consistent = SimulatedSegmenter(), SimulatedSegmenter(errors="consistent")
    assert (iid.spurious_rate, iid.boundary_prob, iid.boundary_px_max) == (1.0, 0.5, 3)
    assert (consistent.spurious_rate, consistent.boundary_prob) == (2.0, 0.75)
    assert consistent.boundary_px_max == 4
    mine = SimulatedSegmenter(errors="consistent", spurious_rate=0.0, boundary_px_max=2)
    assert (mine.spurious_rate, mine.boundary_prob, mine.boundary_px_max) == (0.0, 0.75, 2)
    assert iid.cache_key() == SimulatedSegmenter(spurious_rate=1.0).cache_key()
    with pytest.raises(InputError, match="boundary_px_min <= boundary_px_max"):
        SimulatedSegmenter(errors="consistent", boundary_px_min=5)


def test_the_job_defaults_to_reconstructed_meshes_and_consistent_errors():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", [])
    assert cfg.dataset.mesh == "reconstructed"
    seg = instantiate(cfg.segmenter)
    assert seg.errors == "consistent" and seg.spurious_rate == 2.0


def test_cache_key_names_every_new_parameter():
    a = SimulatedSegmenter(errors="consistent").cache_key()
    assert "errors='consistent'" in a and "score_sigma=" in a and "flip_angle=" in a
    assert SimulatedSegmenter(errors="consistent", flip_angle=0.1).cache_key() != a
