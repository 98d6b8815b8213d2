"""Benchmark class lists (ScanNet200, Replica) shipped with the package as JSON resources."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources


@dataclass(frozen=True)
class ClassInfo:
    """One benchmark class: its label id, name and (ScanNet200 only) frequency split."""

    id: int
    name: str
    split: str | None = None
    train_only: bool = False


def _load(name: str) -> dict:
    return json.loads(resources.files("eval").joinpath("resources", name).read_text())


@cache
def scannet200_classes() -> tuple[ClassInfo, ...]:
    """All 200 ScanNet200 classes (wall and floor included) in the benchmark's order."""
    return tuple(
        ClassInfo(int(c["id"]), c["name"], c["split"], bool(c["train_only"]))
        for c in _load("scannet200_classes.json")["classes"]
    )


@cache
def replica_classes() -> tuple[ClassInfo, ...]:
    """The 48 classes of the Replica 8-scene zero-shot instance protocol."""
    return tuple(
        ClassInfo(int(c["id"]), c["name"]) for c in _load("replica_classes.json")["classes"]
    )


@cache
def replica_scenes() -> tuple[str, ...]:
    """The 8 Replica scenes of the protocol (office0-4, room0-2)."""
    return tuple(_load("replica_classes.json")["scenes"])


SCANNET200_EXCLUDED = ("wall", "floor")
"""Classes excluded from ScanNet200 instance evaluation (198 classes remain)."""
