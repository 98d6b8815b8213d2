"""Placeholder until the `usual` branch lands (progress bars on a TTY)."""

from __future__ import annotations

import sys


def progress(iterable, total=None, desc="", unit="it", enabled=None):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
