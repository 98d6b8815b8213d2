"""Naive level-by-level forms of the pairwise frame tree, the oracles of ``ovmap.ops.tree``.

The package builds the tree one frame at a time (``PairwiseTree``); these build it as the
paper and the SAM3D release describe it: all frames at once, level by level, an odd last node
passing up unchanged. The tests check the streaming mergers against them for every length.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

from ovmap.ops.groups import Groups, check_groups
from ovmap.ops.merge import check_merge_args, merge_frame_pair
from ovmap.ops.sam3d import LabelledCloud, merge_cloud_pair

Node = TypeVar("Node")


def level_by_level(nodes: Sequence[Node], merge: Callable[[Node, Node], Node]) -> Node:
    """Merges (2t, 2t+1) at each level until one node is left."""
    nodes = list(nodes)
    assert nodes, "the tree needs at least one node"
    while len(nodes) > 1:
        nxt = [merge(nodes[i], nodes[i + 1]) for i in range(0, len(nodes) - 1, 2)]
        if len(nodes) % 2:
            nxt.append(nodes[-1])
        nodes = nxt
    return nodes[0]


def merge_tree(
    frames: Sequence[Groups],
    threshold: float | None = None,
    rule: str = "ovmap",
    backend: str | None = None,
    compare: str = "gt",
) -> Groups:
    """OV-MAP's tree over every frame's groups at once (``TreeMerger``'s oracle)."""
    threshold = check_merge_args(rule, threshold, compare)
    for i, f in enumerate(frames):
        check_groups(f, f"frames[{i}]")
    return level_by_level(
        frames, lambda a, b: merge_frame_pair(a, b, threshold, rule, backend, compare)
    )


def merge_cloud_tree(
    clouds: Sequence[LabelledCloud],
    voxel_size: float = 0.05,
    match_radius: float = 1.5,
    ratio: float = 0.5,
    min_group_points: int = 50,
) -> LabelledCloud:
    """SAM3D's tree over every frame cloud at once (``CloudTreeMerger``'s oracle)."""
    args = (voxel_size, match_radius, ratio, min_group_points)
    return level_by_level(clouds, lambda a, b: merge_cloud_pair(a, b, *args))
