"""Progress over long loops: a tqdm bar when a person watches a terminal, nothing otherwise.

Logs of batch jobs (SLURM, CI, ``> log.txt``) stay free of carriage-return bar redraws; there
the loops keep their periodic log lines instead (see ``bar_enabled``).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def bar_enabled(enabled: bool | None = None) -> bool:
    """Whether ``progress`` draws a bar: ``enabled`` itself, or with None whether stderr is a TTY."""
    if enabled is not None:
        return bool(enabled)
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


def progress(
    iterable: Iterable[T],
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool | None = None,
    leave: bool = True,
) -> Iterable[T] | Iterator[T]:
    """``iterable`` wrapped in a tqdm bar on stderr when ``bar_enabled(enabled)``, else itself.

    Args:
        iterable: what the loop walks over.
        total: its length when ``len()`` cannot tell (a generator).
        desc: the bar's label, e.g. the scene name.
        unit: what one item is (``"frame"``, ``"scene"``).
        enabled: True or False forces the bar on or off; None draws it when stderr is a TTY.
        leave: keep the finished bar on screen; False for inner bars (frames within scenes).

    Example:
        >>> items = [1, 2, 3]
        >>> progress(items, enabled=False) is items
        True
    """
    if not bar_enabled(enabled):
        return iterable
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        unit=unit,
        leave=leave,
        dynamic_ncols=True,
        file=sys.stderr,
    )
