"""Greedy one-to-one matching of candidate group pairs in descending overlap ratio."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.ops.scatter import scatter_min


class Matching(NamedTuple):
    """One-to-one matched pairs, in the order the sequential greedy accepts them.

    Attributes:
        a_idx: (P',) int64 matched group of a.
        b_idx: (P',) int64 its partner in b.
    """

    a_idx: Tensor
    b_idx: Tensor


def greedy_match(a_idx: Tensor, b_idx: Tensor, ratio: Tensor) -> Matching:
    """Greedy one-to-one matching of candidate pairs in descending ratio, vectorised.

    The sequential rule: visit candidates by descending ratio — ties by lower a index, then
    lower b index — and accept a pair when neither of its groups is matched yet.

    Here it runs as rounds: every live candidate that is the best live candidate of both its
    a group and its b group (a *mutual best*) is accepted, then every candidate touching an
    accepted group dies. This gives exactly the sequential result. Proof: (ratio desc, a asc,
    b asc) is a strict total order on candidates. Let e be a mutual best in the live set L.
    Every candidate touching e's groups comes after e, so when the sequential pass reaches e
    both groups are free and e is accepted; after it every candidate touching e is rejected.
    Any other live candidate f that does not touch e sees the same earlier accepted pairs
    touching its own groups whether or not e is in L. So greedy(L) = {e} ∪ greedy(L minus e
    and its touching candidates). Mutual bests of one round share no group (two of them
    sharing a group would each have to precede the other), so they can be removed together,
    and the best candidate of L is always a mutual best, so every round makes progress.

    Args:
        a_idx: (P,) int64 a group of each candidate.
        b_idx: (P,) int64 b group of each candidate.
        ratio: (P,) float ratio of each candidate (higher first).

    Returns:
        ``Matching`` in the sequential acceptance order.

    Example:
        >>> m = greedy_match(torch.tensor([0, 0, 1]), torch.tensor([0, 1, 0]),
        ...                  torch.tensor([0.9, 0.8, 0.95]))
        >>> m.a_idx.tolist(), m.b_idx.tolist()
        ([1, 0], [0, 1])
    """
    p = int(a_idx.shape[0])
    device = a_idx.device
    if p == 0:
        return Matching(a_idx.clone(), b_idx.clone())
    num_a, num_b = int(a_idx.max()) + 1, int(b_idx.max()) + 1
    order = torch.argsort(a_idx * num_b + b_idx, stable=True)
    order = order[torch.argsort(-ratio[order].to(torch.float64), stable=True)]
    ra, rb = a_idx[order], b_idx[order]  # (P,) candidates by rank: position = rank
    rank = torch.arange(p, device=device)
    used_a = torch.zeros(num_a, dtype=torch.bool, device=device)
    used_b = torch.zeros(num_b, dtype=torch.bool, device=device)
    live = rank
    accepted = []
    while live.numel():
        la, lb = ra[live], rb[live]
        best_a, _ = scatter_min(live, la, num_a, fill=p)  # (G_a,) best live rank per a group
        best_b, _ = scatter_min(live, lb, num_b, fill=p)
        take = live[(best_a[la] == live) & (best_b[lb] == live)]
        accepted.append(take)
        used_a[ra[take]] = True
        used_b[rb[take]] = True
        live = live[~(used_a[ra[live]] | used_b[rb[live]])]
    acc = torch.sort(torch.cat(accepted)).values
    return Matching(ra[acc], rb[acc])
