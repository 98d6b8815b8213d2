"""Scatter/segment reductions: torch-scatter when it imports, an identical pure-torch path otherwise.

Every reduction of the project goes through this module (DESIGN.md, "Boundaries"), so the two
backends are kept equal by one test (tests/ops/test_scatter.py).
"""

from __future__ import annotations

import torch
from torch import Tensor

try:  # pragma: no cover - depends on the environment
    import torch_scatter as _ts
except ImportError:  # pragma: no cover
    _ts = None

HAS_TORCH_SCATTER = _ts is not None


def _use_ts(backend: str | None) -> bool:
    if backend is None:
        return HAS_TORCH_SCATTER
    if backend == "torch_scatter" and not HAS_TORCH_SCATTER:
        raise RuntimeError("backend='torch_scatter' asked for, but torch_scatter does not import")
    return backend == "torch_scatter"


def scatter_sum(src: Tensor, index: Tensor, dim_size: int, backend: str | None = None) -> Tensor:
    """Sums ``src`` (E, *) into ``dim_size`` bins by ``index`` (E,) int64 → (dim_size, *).

    Example:
        >>> scatter_sum(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0, 2, 0]), 3).tolist()
        [4.0, 0.0, 2.0]
    """
    if _use_ts(backend):
        return _ts.scatter(src, index, dim=0, dim_size=dim_size, reduce="sum")
    out = torch.zeros((dim_size, *src.shape[1:]), dtype=src.dtype, device=src.device)
    idx = index.view(-1, *([1] * (src.ndim - 1))).expand_as(src)
    return out.scatter_add_(0, idx, src)


def scatter_count(index: Tensor, dim_size: int) -> Tensor:
    """Counts entries per bin: (E,) int64 → (dim_size,) int64.

    Example:
        >>> scatter_count(torch.tensor([0, 2, 0]), 3).tolist()
        [2, 0, 1]
    """
    return torch.bincount(index, minlength=dim_size)[:dim_size]


def _scatter_extreme(
    src: Tensor, index: Tensor, dim_size: int, mode: str, fill: float, backend: str | None
) -> tuple[Tensor, Tensor]:
    # Values: reduce; arg: the smallest entry position attaining the extreme (deterministic ties).
    if _use_ts(backend):
        fn = _ts.scatter_min if mode == "amin" else _ts.scatter_max
        values, _ = fn(src, index, dim=0, dim_size=dim_size)
        empty = scatter_count(index, dim_size) == 0
        values = values.masked_fill(empty, fill)
    else:
        values = torch.full((dim_size,), fill, dtype=src.dtype, device=src.device)
        values = values.scatter_reduce(0, index, src, reduce=mode, include_self=False)
        empty = scatter_count(index, dim_size) == 0
        values = values.masked_fill(empty, fill)
    hit = src == values[index]
    pos = torch.arange(src.shape[0], device=src.device)
    big = torch.full((dim_size,), src.shape[0], dtype=torch.int64, device=src.device)
    arg = big.scatter_reduce(0, index[hit], pos[hit], reduce="amin", include_self=True)
    arg = arg.masked_fill(arg == src.shape[0], -1)
    return values, arg


def scatter_min(
    src: Tensor,
    index: Tensor,
    dim_size: int,
    fill: float = float("inf"),
    backend: str | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-bin minimum of 1-D ``src`` and the first entry attaining it (-1 for empty bins).

    Args:
        src: (E,) values.
        index: (E,) int64 bin of each value in ``[0, dim_size)``.
        dim_size: number of bins.
        fill: value of empty bins.

    Returns:
        ``(values (dim_size,), argmin (dim_size,) int64)``; ties go to the lowest entry position.

    Example:
        >>> v, a = scatter_min(torch.tensor([3.0, 1.0, 1.0]), torch.tensor([0, 0, 0]), 2)
        >>> v.tolist(), a.tolist()
        ([1.0, inf], [1, -1])
    """
    return _scatter_extreme(src, index, dim_size, "amin", fill, backend)


def scatter_max(
    src: Tensor,
    index: Tensor,
    dim_size: int,
    fill: float = float("-inf"),
    backend: str | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-bin maximum of 1-D ``src`` and the first entry attaining it (-1 for empty bins).

    Example:
        >>> v, a = scatter_max(torch.tensor([3, 5, 5]), torch.tensor([1, 1, 1]), 2, fill=0)
        >>> v.tolist(), a.tolist()
        ([0, 5], [-1, 1])
    """
    return _scatter_extreme(src, index, dim_size, "amax", fill, backend)
