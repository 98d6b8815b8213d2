"""Dominant superpoint voting against a naive counting loop."""

import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.groups import make_groups
from ovmap.ops.vote import instances_from_votes, vote_superpoints
from ovmap.stages.vote import VoteStage


def _random_case(seed, n=50, s=8, g_max=6):
    g = torch.Generator().manual_seed(seed)
    superpoint = torch.randint(0, s, (n,), generator=g)
    num_groups = int(torch.randint(1, g_max + 1, (1,), generator=g))
    e = int(torch.randint(0, 3 * n, (1,), generator=g))
    groups = make_groups(
        torch.randint(0, n, (e,), generator=g),
        torch.randint(0, num_groups, (e,), generator=g),
        torch.ones(num_groups),
        torch.zeros(num_groups, dtype=torch.long),
        torch.ones(num_groups, dtype=torch.long),
        votes=torch.randint(1, 3, (e,), generator=g),  # small counts: many ties
    )
    return superpoint, groups, s


def _naive_vote(superpoint, groups, s):
    dominant, support = [], []
    for a in range(s):
        tally = {}
        for p, k, v in zip(
            groups.point_idx.tolist(), groups.group_idx.tolist(), groups.votes.tolist()
        ):
            if int(superpoint[p]) == a:
                tally[k] = tally.get(k, 0) + v
        if not tally:
            dominant.append(-1)
            support.append(0.0)
            continue
        best = max(tally.values())
        dominant.append(min(k for k, v in tally.items() if v == best))
        support.append(best / sum(tally.values()))
    return dominant, support


@pytest.mark.parametrize("seed", range(20))
def test_vote_matches_naive(seed):
    superpoint, groups, s = _random_case(seed)
    got = vote_superpoints(superpoint, groups, s)
    dominant, support = _naive_vote(superpoint, groups, s)
    assert got.dominant.tolist() == dominant
    assert torch.allclose(got.support, torch.tensor(support))
    point_group = instances_from_votes(superpoint, got.dominant)
    assert point_group.tolist() == [dominant[int(a)] for a in superpoint]


def test_votes_weigh_and_ties_go_to_lowest_group():
    # superpoint 0 = points 0..3. group 1 covers 3 points once, group 2 covers 1 point 3 times
    # plus one more point once: 4 votes vs 3 -> group 2. superpoint 1: tie 1 vs 1 -> group 0.
    t = torch.tensor
    groups = make_groups(
        t([0, 1, 2, 3, 2, 4, 5]),
        t([1, 1, 1, 2, 2, 0, 3]),
        torch.ones(4),
        torch.zeros(4, dtype=torch.long),
        torch.ones(4, dtype=torch.long),
        votes=t([1, 1, 1, 3, 1, 1, 1]),
    )
    r = vote_superpoints(t([0, 0, 0, 0, 1, 1, 2]), groups, 3)
    assert r.dominant.tolist() == [2, 0, -1]
    assert torch.allclose(r.support, torch.tensor([4 / 7, 0.5, 0.0]))


def test_no_groups_and_errors():
    empty = make_groups(
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0),
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
    )
    r = vote_superpoints(torch.tensor([0, 1]), empty, 2)
    assert r.dominant.tolist() == [-1, -1]
    with pytest.raises(InputError, match=r"0\.\.1"):
        vote_superpoints(torch.tensor([0, 2]), empty, 2)
    superpoint, groups, s = _random_case(0)
    with pytest.raises(InputError, match="N = 3"):
        vote_superpoints(superpoint[:3], groups, s)


def test_vote_stage():
    superpoint, groups, _ = _random_case(3)
    out = VoteStage()(superpoint, groups)
    ref = vote_superpoints(superpoint, groups, int(superpoint.max()) + 1)
    assert torch.equal(out.dominant, ref.dominant)
    assert torch.equal(out.point_group, ref.dominant[superpoint])
