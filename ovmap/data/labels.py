"""ScanNet's label table ``scannetv2-labels.combined.tsv``: raw category → ScanNet200 id."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping
from pathlib import Path

from ovmap.errors import InputError
from ovmap.utils.io import read_text, write_text_atomic

LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"
"""File name of the table; ScanNet ships it at the dataset root."""

_COLUMNS = ("id", "raw_category", "category", "count", "nyu40id")


def read_label_map(path: str | Path) -> dict[str, int]:
    """Reads ``raw_category`` → ``id`` (ScanNet200's id space) from a ScanNet label tsv.

    Args:
        path: the ``scannetv2-labels.combined.tsv`` file (tab-separated, header row naming at
            least ``id`` and ``raw_category``).

    Returns:
        dict from raw category (as the aggregation files write labels) to its class id.

    Raises:
        InputError: naming the file when it is missing (it ships with ScanNet), lacks the
            columns, or has a non-integer id.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = write_label_map(tmp, {"chair": 2, "coffee table": 24})
        ...     read_label_map(f"{tmp}/{LABEL_MAP_NAME}")
        {'chair': 2, 'coffee table': 24}
    """
    path = Path(path)
    text = read_text(
        path,
        "label table",
        f"label table not found; expected ScanNet's {LABEL_MAP_NAME} here (it ships with "
        "ScanNet, at the dataset root beside scans/)",
    )
    reader = csv.DictReader(io.StringIO(text), delimiter="\t")
    missing = [c for c in ("id", "raw_category") if c not in (reader.fieldnames or [])]
    if missing:
        raise InputError(
            f"label table lacks column(s) {missing}; header is {reader.fieldnames}", path=path
        )
    table: dict[str, int] = {}
    for line, row in enumerate(reader, start=2):
        raw, value = row["raw_category"], row["id"]
        if raw is None or value is None:
            raise InputError(f"line {line} has too few columns", path=path)
        try:
            table[raw] = int(value)
        except ValueError:
            raise InputError(f"line {line}: id {value!r} is not an integer", path=path) from None
    return table


def write_label_map(root: str | Path, classes: Mapping[str, int] | Iterable) -> Path:
    """Writes a small ``scannetv2-labels.combined.tsv`` at ``root`` (each class its own raw name).

    Args:
        root: the dataset root (the file lands at ``root/scannetv2-labels.combined.tsv``).
        classes: name → id mapping, or objects with ``id`` and ``name`` (``scannet200_classes()``).

    Returns:
        The written file's path.
    """
    if isinstance(classes, Mapping):
        pairs = [(str(k), int(v)) for k, v in classes.items()]
    else:
        pairs = [(str(c.name), int(c.id)) for c in classes]
    lines = ["\t".join(_COLUMNS)]
    lines += [f"{i}\t{name}\t{name}\t1\t0" for name, i in pairs]
    path = Path(root) / LABEL_MAP_NAME
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
