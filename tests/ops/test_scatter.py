"""Scatter reductions: torch-scatter and the pure-torch path agree, and both match a naive loop."""

import pytest
import torch

from ovmap.ops import scatter as S

BACKENDS = ["torch"] + (["torch_scatter"] if S.HAS_TORCH_SCATTER else [])


def _naive_extreme(src, index, n, fn, fill):
    values, args = [], []
    for b in range(n):
        pos = [i for i in range(len(index)) if int(index[i]) == b]
        if not pos:
            values.append(fill)
            args.append(-1)
            continue
        best = fn(float(src[i]) for i in pos)
        values.append(best)
        args.append(min(i for i in pos if float(src[i]) == best))
    return values, args


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", range(5))
def test_scatter_ops_match_naive(backend, seed):
    g = torch.Generator().manual_seed(seed)
    n = 7
    index = torch.randint(0, n - 1, (40,), generator=g)  # bin n-1 stays empty
    src = torch.randint(0, 5, (40,), generator=g).float()  # many ties
    got = S.scatter_sum(src, index, n, backend=backend)
    want = [sum(float(src[i]) for i in range(40) if int(index[i]) == b) for b in range(n)]
    assert got.tolist() == want
    for fn, op, fill in ((min, S.scatter_min, float("inf")), (max, S.scatter_max, float("-inf"))):
        v, a = op(src, index, n, backend=backend)
        wv, wa = _naive_extreme(src, index, n, fn, fill)
        assert v.tolist() == wv and a.tolist() == wa


def test_scatter_sum_rows():
    src = torch.arange(6.0).view(3, 2)
    out = S.scatter_sum(src, torch.tensor([1, 1, 0]), 2, backend="torch")
    assert out.tolist() == [[4.0, 5.0], [2.0, 4.0]]


@pytest.mark.skipif(not S.HAS_TORCH_SCATTER, reason="torch_scatter not installed")
def test_backends_identical_on_large_input():
    g = torch.Generator().manual_seed(1)
    index = torch.randint(0, 1000, (100_000,), generator=g)
    src = torch.rand(100_000, generator=g)
    for op in (S.scatter_min, S.scatter_max):
        a = op(src, index, 1001, backend="torch")
        b = op(src, index, 1001, backend="torch_scatter")
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert torch.allclose(
        S.scatter_sum(src, index, 1001, backend="torch"),
        S.scatter_sum(src, index, 1001, backend="torch_scatter"),
    )
