"""The records stages hand each other: typed calls (no ``Any``), one documented dataclass each."""

import dataclasses
import inspect
import re
import types
import typing

import pytest
import torch
from torch import Tensor

import ovmap.stages
from ovmap.embed.stage import EmbedStage
from ovmap.ops.groups import BestView, Groups, make_groups
from ovmap.ops.lift import LiftedMasks, mask_scores
from ovmap.stages import (
    LiftResult,
    LiftStage,
    MaskClusteringResult,
    MaskClusteringStage,
    MergedGroups,
    MergeStage,
    PostprocessResult,
    PostprocessStage,
    Superpoints,
    SuperpointStage,
    UnprojectLiftStage,
    VotedGroups,
    VoteStage,
)
from ovmap.stages.lift import groups_from_lift, groups_per_frame
from tests.ops.tree_oracle import merge_tree

STAGES = [getattr(ovmap.stages, n) for n in ovmap.stages.__all__ if n.endswith("Stage")]
STAGES.append(EmbedStage)

# The calls that hand a stage's output on; helpers such as ``MergeStage.start`` or
# ``EmbedStage.crops`` give op-level structures to the stage's own next step.
OUTPUT_METHODS = ("__call__", "run")

# Each stage's output record, and the module that must define it (beside the stage).
RECORDS = {
    LiftStage: (LiftResult, "ovmap.stages.lift"),
    UnprojectLiftStage: (LiftResult, "ovmap.stages.lift"),
    MergeStage: (MergedGroups, "ovmap.stages.merge"),
    SuperpointStage: (Superpoints, "ovmap.stages.superpoints"),
    VoteStage: (VotedGroups, "ovmap.stages.vote"),
    PostprocessStage: (PostprocessResult, "ovmap.stages.postprocess"),
    MaskClusteringStage: (MaskClusteringResult, "ovmap.stages.maskclustering"),
}


def _methods(cls):
    """(name, function) of the class's own public methods, ``__init__`` and ``__call__``,
    inherited ones included (but not ``object``'s)."""
    out = []
    for name, fn in inspect.getmembers(cls, inspect.isfunction):
        if name.startswith("_") and name not in ("__init__", "__call__"):
            continue
        if not getattr(fn, "__module__", "").startswith("ovmap"):
            continue
        out.append((name, fn))
    return out


def _mentions_any(hint) -> bool:
    if hint is typing.Any:
        return True
    return any(_mentions_any(a) for a in typing.get_args(hint))


def _members(hint):
    """The types of a hint, a union split into its members."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return list(typing.get_args(hint))
    return [hint]


def test_every_stage_is_listed():
    names = {c.__name__ for c in STAGES}
    assert {"DepthStage", "LiftStage", "UnprojectLiftStage", "MergeStage"} <= names
    assert {"SAM3DMergeStage", "SuperpointStage", "VoteStage", "PostprocessStage"} <= names
    assert "EmbedStage" in names
    assert EmbedStage.__module__ == "ovmap.embed.stage"  # saved maps' configs name this path


@pytest.mark.parametrize("cls", STAGES, ids=lambda c: c.__name__)
def test_stage_methods_are_fully_typed_without_any(cls):
    methods = _methods(cls)
    assert "__call__" in dict(methods), f"{cls.__name__} has no __call__"
    for name, fn in methods:
        where = f"{cls.__name__}.{name}"
        hints = typing.get_type_hints(fn)
        params = list(inspect.signature(fn).parameters.values())
        for p in params:
            if p.name == "self":
                continue
            assert p.name in hints, f"{where}: parameter {p.name!r} has no annotation"
            assert not _mentions_any(hints[p.name]), f"{where}: parameter {p.name!r} is Any"
        if name == "__init__":
            continue
        assert "return" in hints, f"{where}: no return annotation"
        assert not _mentions_any(hints["return"]), f"{where}: returns Any"


@pytest.mark.parametrize("cls", STAGES, ids=lambda c: c.__name__)
def test_stage_outputs_are_tensors_or_dataclasses(cls):
    for name in OUTPUT_METHODS:
        fn = getattr(cls, name, None)
        if fn is None:
            continue
        for t in _members(typing.get_type_hints(fn)["return"]):
            assert t is Tensor or (inspect.isclass(t) and dataclasses.is_dataclass(t)), (
                f"{cls.__name__}.{name} returns {t!r}: a stage hands on a Tensor or a dataclass "
                "(not a NamedTuple, tuple or Any)"
            )


@pytest.mark.parametrize("cls", list(RECORDS), ids=lambda c: c.__name__)
def test_each_stage_returns_its_record_defined_beside_it(cls):
    record, module = RECORDS[cls]
    returned = {
        t
        for name in OUTPUT_METHODS
        if hasattr(cls, name)
        for t in _members(typing.get_type_hints(getattr(cls, name))["return"])
    }
    assert record in returned, f"{cls.__name__} does not return {record.__name__}"
    assert record.__module__ == module == cls.__module__
    assert dataclasses.is_dataclass(record) and not issubclass(record, tuple)


def _attributes(doc: str) -> dict[str, str]:
    """``name: description`` lines of a Google-style ``Attributes:`` section."""
    section = doc.split("Attributes:", 1)[1]
    indent = re.search(r"\n( +)\w", section).group(1)
    out = {}
    for m in re.finditer(rf"\n{indent}(\w+): (.*)", section):
        out[m.group(1)] = m.group(2)
    return out


RECORD_TYPES = sorted({r for r, _ in RECORDS.values()}, key=lambda r: r.__name__)


@pytest.mark.parametrize("record", RECORD_TYPES, ids=lambda r: r.__name__)
def test_records_document_every_field_with_its_shape(record):
    doc = inspect.getdoc(record) or ""
    assert "Attributes:" in doc, f"{record.__name__} has no Attributes: section"
    described = _attributes(doc)
    hints = typing.get_type_hints(record)
    for field in dataclasses.fields(record):
        assert field.name in described, f"{record.__name__}.{field.name} is not documented"
        if hints[field.name] is Tensor:
            assert re.match(r"\([^)]*\) \w+", described[field.name]), (
                f"{record.__name__}.{field.name}: a tensor's description starts with its shape "
                f"and dtype, e.g. '(N,) int64'; got {described[field.name]!r}"
            )


# ------------------------------------------------------------------ the best view (eq. 5)


def _lift_result():
    t = torch.tensor
    # frame 0 label 1 (points 3, 4), frame 2 labels 1 and 3 (point 5; points 1, 2)
    lifted = LiftedMasks(t([4, 5, 3, 2, 1]), t([0, 1, 0, 2, 2]), t([0, 2, 2]), t([1, 1, 3]),
                         t([10, 20, 30]), t([2, 1, 2]))  # fmt: skip
    scores = mask_scores(lifted.pixel_count, lifted.point_count, alpha=1.0, beta=1.0)
    return LiftResult(lifted, scores, t([100, 120, 120]))


def test_lift_result_best_is_each_masks_eq5_record():
    res = _lift_result()
    best = res.best
    assert best.score.tolist() == [12.0, 21.0, 32.0]  # α · pixels + β · points
    assert best.frame.tolist() == [100, 120, 120] and best.label.tolist() == [1, 1, 3]
    assert best.score.dtype == torch.float32 and best.frame.dtype == best.label.dtype == torch.int64
    whole = groups_from_lift(res)
    for f in BestView._fields:
        u, v = getattr(whole.best, f), getattr(best, f)
        assert (u is None and v is None) or torch.equal(u, v), f


def test_merged_groups_carry_the_winning_view_and_round_trip():
    res = _lift_result()
    leaves = groups_per_frame(res, num_frames=3)
    merged = MergeStage(rule="none")(leaves)
    assert isinstance(merged, MergedGroups) and merged.num_groups == 3
    again = MergedGroups.from_groups(merged.as_groups())
    assert isinstance(merged.as_groups(), Groups)
    for f in ("point_idx", "group_idx", "votes"):
        assert torch.equal(getattr(again, f), getattr(merged, f))
    # two overlapping masks merge; the group keeps the higher-scored one's frame and label
    one = torch.ones(1)
    a = make_groups(torch.tensor([0, 1, 2]), torch.zeros(3, dtype=torch.long), one * 5,
                    torch.tensor([7]), torch.tensor([2]))  # fmt: skip
    b = make_groups(torch.tensor([0, 1, 2, 3]), torch.zeros(4, dtype=torch.long), one * 9,
                    torch.tensor([8]), torch.tensor([4]))  # fmt: skip
    merged = MergeStage()([a, b])
    assert merged.num_groups == 1
    assert (merged.best.score.tolist(), merged.best.frame.tolist()) == ([9.0], [8])
    assert merged.best.label.tolist() == [4]
    want = merge_tree([a, b], 0.3)
    assert torch.equal(merged.point_idx, want.point_idx) and torch.equal(merged.votes, want.votes)


def test_vote_stage_takes_the_merge_record_or_bare_groups():
    merged = MergeStage(rule="none")(groups_per_frame(_lift_result(), num_frames=3))
    superpoint = torch.tensor([0, 0, 1, 1, 2, 3])
    sp = Superpoints.of(superpoint)
    assert sp.num_superpoints == 4
    voted = VoteStage()(sp.superpoint, merged, sp.num_superpoints)
    bare = VoteStage()(superpoint, merged.as_groups())
    assert isinstance(voted, VotedGroups)
    for f in ("point_group", "dominant", "support"):
        assert torch.equal(getattr(voted, f), getattr(bare, f)), f
    assert Superpoints.of(torch.zeros(0, dtype=torch.long)).num_superpoints == 0
