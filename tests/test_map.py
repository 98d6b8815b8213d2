"""InstanceMap: checks, save/load round trip, clear errors for foreign files."""

import numpy as np
import pytest
import torch

from ovmap.errors import InputError
from ovmap.map import InstanceMap


def _map(k=2, with_features=True):
    n = 6
    return InstanceMap(
        scene_name="s0",
        points=torch.rand(n, 3),
        colors=torch.zeros(n, 3, dtype=torch.uint8),
        point_instance=torch.tensor([0, 0, 1, -1, 1, 1]),
        scores=torch.tensor([0.5, 0.9]),
        features=torch.nn.functional.normalize(torch.rand(k, 4), dim=1) if with_features else None,
        config={"a": 1},
    )


def test_round_trip(tmp_path):
    m = _map()
    path = m.save(tmp_path / "m.npz")
    back = InstanceMap.load(path)
    assert torch.equal(back.point_instance, m.point_instance)
    assert torch.allclose(back.features, m.features) and back.config == {"a": 1}
    assert back.instance_sizes().tolist() == [2, 3]
    assert back.masks().sum(1).tolist() == [2, 3]
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]  # no temp files left


def test_checks_and_errors(tmp_path):
    with pytest.raises(InputError, match=r"point_instance must lie in -1\.\.0"):
        InstanceMap(
            "s",
            torch.rand(2, 3),
            torch.zeros(2, 3, dtype=torch.uint8),
            torch.tensor([0, 1]),
            torch.ones(1),
        )
    with pytest.raises(InputError, match="no instance map file"):
        InstanceMap.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(2))
    with pytest.raises(InputError, match="missing"):
        InstanceMap.load(bad)
    with pytest.raises(InputError, match=r"saved as \.npz"):
        _map().save(tmp_path / "m.pt")
