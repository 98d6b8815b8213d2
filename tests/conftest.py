"""Fixtures of every test: ovmap's console scripts run as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import ClassVar

import pytest

ROOT = Path(__file__).resolve().parents[1]


class ConsoleScripts:
    """Runs the installed ``ovmap``, ``ovmap-eval``, ``ovmap-query`` … beside this Python."""

    def run(self, tool: str, *args, timeout: float = 600, ok: bool = True):
        """``tool args…`` from the repository root; with ``ok``, asserts it exits 0 and shows
        the end of its stderr when it does not."""
        exe = Path(sys.executable).with_name(tool)
        proc = subprocess.run(
            [str(exe), *map(str, args)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=timeout,
        )
        if ok:
            assert proc.returncode == 0, f"{tool} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
        return proc

    def eval_class_agnostic(self, pred_dir: Path, gt_dir: Path, out: Path) -> dict:
        """``ovmap-eval`` of benchmark files with the class-agnostic protocol; its JSON."""
        self.run(
            "ovmap-eval",
            *("--pred-dir", pred_dir, "--gt-dir", gt_dir),
            *("--benchmark", "class_agnostic", "--out", out),
            timeout=300,
        )
        return json.loads(Path(out).read_text())


@pytest.fixture
def scripts() -> ConsoleScripts:
    return ConsoleScripts()


@pytest.fixture(autouse=True)
def _threads_put_back():
    """A test that runs a job in this process (``run``, ``run_live``) applies its thread policy
    here (``ovmap.utils.threads``); the next test starts with the pools and the read-ahead as
    they were."""
    from ovmap.utils.threads import restore_threads, save_threads

    saved = save_threads()
    yield
    restore_threads(saved)


class BadInputMatrix:
    """Outcome categories of the bad-input matrix rows (tests/test_bad_inputs.py) this session."""

    LABELS: ClassVar[dict[str, str]] = {
        "clear": "clear error",
        "skip": "documented skip",
        "refused": "security refusal",
        "other": "other (ok runs)",
    }

    def __init__(self):
        self.ran: set[str] = set()
        self.categories: dict[str, str] = {}

    def attempted(self, row_id: str) -> None:
        self.ran.add(row_id)

    def passed(self, row_id: str, category: str) -> None:
        self.categories[row_id] = category

    def summary(self) -> str:
        counts = Counter(self.categories.values())
        parts = ", ".join(f"{counts[k]} {label}" for k, label in self.LABELS.items())
        line = f"bad-input matrix: {parts} — {len(self.categories)} rows"
        failed = len(self.ran) - len(self.categories)
        return line + (f" ({failed} of {len(self.ran)} rows run did not pass)" if failed else "")


_MATRIX = pytest.StashKey[BadInputMatrix]()


@pytest.fixture(scope="session")
def bad_input_matrix(request) -> BadInputMatrix:
    """Where each matrix row records its category once all its assertions passed."""
    return request.config.stash.setdefault(_MATRIX, BadInputMatrix())


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    matrix = config.stash.get(_MATRIX, None)
    if matrix is not None and matrix.ran:
        terminalreporter.write_sep("-", "bad-input matrix")
        terminalreporter.write_line(matrix.summary())
