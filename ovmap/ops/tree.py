"""The pairwise frame tree both merges build: frames merged in pairs (2t, 2t+1), level by level.

OV-MAP's merge (``ovmap.ops.merge.TreeMerger``, the paper's Sec. III-B) and SAM3D's
(``ovmap.ops.sam3d.CloudTreeMerger``, the release's ``seg_pcd``) share one shape: at level l,
node j covers frames [j·2^l, (j+1)·2^l); an odd last node passes up to the next level unchanged;
the tree ends when one node is left. ``PairwiseTree`` builds that tree one frame at a time,
holding O(log T) nodes, and gives the tree of the frames pushed so far at any point.

Why the streaming form is the level-by-level tree, for any T:

- The stack holds complete nodes of strictly decreasing level, a binary counter of the frames
  pushed: a new level-0 node merges (as the right side) with the top while their levels agree.
  After T pushes it holds one complete node for each set bit of T, the level-l one covering the
  frames of that bit's block, exactly the level-l node the level-by-level tree builds there.
- At level l, the level-by-level tree's last node [⌊T/2^l⌋·2^l, T) is partial when
  T mod 2^l ≠ 0. It merges (as the right side) with the full node before it exactly when bit l
  of T is set (that full node is the stack's level-l node) and otherwise passes up unchanged.
- So ``fold`` walks the stack from the lowest level up, carrying the partial node and merging
  ``(stack node, carry)`` at each stack entry: the same merges, in the same order, with the
  same left and right sides.

A merge that is not idempotent on a node passing up would break the argument; both merges here
are (SAM3D's small-group filter runs when a node is paired, and filtering twice is filtering
once; see ``CloudTreeMerger``). The level-by-level forms live in the tests as naive oracles
(``tests/ops/tree_oracle.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

Node = TypeVar("Node")


class PairwiseTree(Generic[Node]):
    """The pairwise frame tree, built one leaf at a time (see the module docstring).

    Args:
        merge: ``merge(left, right)`` of two neighbouring nodes, left covering the earlier
            frames.

    Example:
        >>> tree = PairwiseTree(lambda a, b: f"({a}{b})")
        >>> for leaf in "abcde":
        ...     tree.push(leaf)
        >>> tree.num_leaves, tree.num_nodes, tree.fold()
        (5, 2, '(((ab)(cd))e)')
    """

    def __init__(self, merge: Callable[[Node, Node], Node]):
        self.merge = merge
        self.num_leaves = 0
        self._stack: list[tuple[int, Node]] = []

    @property
    def num_nodes(self) -> int:
        """Complete nodes held now: the set bits of the leaves pushed (<= log2(T) + 1)."""
        return len(self._stack)

    def nodes(self) -> list[Node]:
        """The held nodes, highest level (earliest frames) first."""
        return [node for _, node in self._stack]

    def push(self, leaf: Node) -> None:
        """Adds the next frame's leaf, merging the complete nodes it closes."""
        node, level = leaf, 0
        while self._stack and self._stack[-1][0] == level:
            _, left = self._stack.pop()
            node = self.merge(left, node)
            level += 1
        self._stack.append((level, node))
        self.num_leaves += 1

    def fold(self) -> Node:
        """The tree of the leaves pushed so far (its root), leaving the stream open.

        Raises ``ValueError`` when nothing was pushed (callers check first and name
        themselves in an ``InputError``)."""
        if not self._stack:
            raise ValueError("PairwiseTree.fold: no leaf was pushed")
        carry = None
        for _, node in reversed(self._stack):  # lowest level first
            carry = node if carry is None else self.merge(node, carry)
        return carry

    def clear(self) -> None:
        """Drops every node held (a new stream)."""
        self._stack = []
        self.num_leaves = 0
