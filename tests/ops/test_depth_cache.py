"""The synthetic-depth cache of the depth stage: rendered once, read back identically."""

import torch

from ovmap.stages.depth import DepthStage
from ovmap.synthetic import make_synthetic_scene


def test_depth_cache_round_trip_and_key(tmp_path, monkeypatch):
    scene = make_synthetic_scene("tiny", seed=0)
    frames = [scene.frames[i] for i in range(3)]
    first = DepthStage("synthetic", cache_dir=str(tmp_path))
    first.prepare(scene)
    a = first(scene.points, frames)
    files = sorted(tmp_path.rglob("*.npy"))
    assert len(files) == 3

    again = DepthStage("synthetic", cache_dir=str(tmp_path))
    again.prepare(scene)
    monkeypatch.setattr(
        again, "_render", lambda *a, **k: (_ for _ in ()).throw(AssertionError("re-rendered"))
    )
    assert torch.equal(again(scene.points, frames), a)

    other = DepthStage("synthetic", splat_scale=1.5, cache_dir=str(tmp_path))
    other.prepare(scene)
    other(scene.points, frames[:1])
    assert len(sorted(tmp_path.rglob("*.npy"))) == 4  # another setting, another folder
    sup = DepthStage("supplemented", cache_dir=str(tmp_path))
    sup.prepare(scene)
    raw = torch.stack([f.depth for f in frames])
    expected = torch.where((raw == 0) | (a == 0), a, raw)
    assert torch.equal(sup(scene.points, frames), expected)  # shares the synthetic cache
