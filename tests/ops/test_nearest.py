"""``nearest_within`` against scipy's ``cKDTree.query(k=1, distance_upper_bound=r)``."""

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from ovmap.errors import InputError
from ovmap.ops import nearest_numba
from ovmap.ops.nearest_numba import nearest_within


def _tree(ref, query, radius):
    dist, index = cKDTree(ref.double().numpy()).query(
        query.double().numpy(), k=1, distance_upper_bound=radius
    )
    far = ~(dist <= radius)
    index[far], dist[far] = -1, np.inf
    return dist, index


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("grid", [True, False])
def test_nearest_within_is_the_trees_bounded_query(seed, grid, monkeypatch):
    """Random float32 clouds, queries inside, around and far outside the references' box, on
    the dense grid and on the tree beyond ``MAX_CELLS`` (random coordinates: no exact ties)."""
    if not grid:
        monkeypatch.setattr(nearest_numba, "MAX_CELLS", 1)
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(3000, 3, generator=g) * torch.tensor([2.0, 1.0, 0.5])
    query = torch.rand(5000, 3, generator=g) * 3.0 - 0.5
    query[:10] += 100.0
    for radius in (0.01, 0.05, 0.3):
        dist, index = nearest_within(ref, query, radius)
        want_d, want_i = _tree(ref, query, radius)
        assert index.tolist() == want_i.tolist()
        assert np.allclose(dist.numpy()[want_i >= 0], want_d[want_i >= 0], rtol=0, atol=1e-12)
        assert np.isinf(dist.numpy()[want_i < 0]).all()


def test_nearest_within_edges_and_errors():
    """A point at exactly the radius counts; a tie goes to the lower index; empty inputs; bad
    radius and shapes are input errors."""
    ref = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0]], dtype=torch.float64)
    d, i = nearest_within(ref, torch.tensor([[1.0, 0, 0], [0.0, 0, 0], [3.5, 0, 0]]), 1.0)
    assert i.tolist() == [0, 0, -1] and d[:2].tolist() == [1.0, 0.0]
    d, i = nearest_within(torch.zeros(0, 3), torch.zeros(2, 3), 1.0)
    assert i.tolist() == [-1, -1] and torch.isinf(d).all()
    assert nearest_within(ref, torch.zeros(0, 3), 1.0)[1].shape == (0,)
    for radius in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="radius"):
            nearest_within(ref, ref, radius)
    with pytest.raises(InputError, match=r"query must be \(N, 3\)"):
        nearest_within(ref, torch.zeros(4, 2), 1.0)
    with pytest.raises(InputError, match="ref has non-finite"):
        nearest_within(torch.tensor([[float("nan"), 0, 0]]), ref, 1.0)
