"""Fixtures of every test: ovmap's console scripts run as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
