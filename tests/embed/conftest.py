"""Shared fixtures of the embed tests: the tiny synthetic scene with a GT instance map."""

from __future__ import annotations

import pytest
import torch

from ovmap.data.synthetic.dataset import make_synthetic_scene
from ovmap.data.types import ListFrameSource, Scene
from ovmap.map import InstanceMap


@pytest.fixture(scope="session")
def tiny():
    """(scene whose frames are held in memory, GT pixel counts (K, T), GT ids (K,))."""
    scene = make_synthetic_scene("tiny", seed=0)
    frames = [scene.frames[i] for i in range(len(scene.frames))]
    ids = torch.unique(scene.gt.instance_ids)
    counts = torch.tensor(
        [[int((f.instance_ids == g).sum()) for f in frames] for g in ids.tolist()]
    )
    held = Scene(
        scene.name, scene.points, scene.colors, scene.faces, ListFrameSource(frames), scene.gt
    )
    return held, counts, ids


@pytest.fixture
def tiny_imap(tiny):
    """GT instance map: point_instance = dense index of the GT id, best view = the frame with
    most GT pixels of the object."""
    scene, counts, ids = tiny
    return InstanceMap(
        scene.name,
        scene.points,
        scene.colors,
        torch.searchsorted(ids, scene.gt.instance_ids),
        torch.ones(len(ids)),
        best_view=counts.argmax(1),
    )
