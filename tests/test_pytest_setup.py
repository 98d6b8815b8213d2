"""The test suite runs the same through `pytest` as through `python -m pytest`."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bare_pytest_finds_the_eval_package_not_tests_eval():
    # `pytest` (unlike `python -m pytest`) does not put the project root on sys.path, and
    # tests/eval/ would then be imported as a namespace package named `eval`.
    exe = Path(sys.executable).with_name("pytest")
    proc = subprocess.run(
        [str(exe), "-q", "tests/test_export.py", "-k", "round_trip or errors"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "passed" in proc.stdout
