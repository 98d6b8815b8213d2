"""A bounded CPU load for benchmarks: N processes spinning on arithmetic while a timing runs
(``benchmarks/bench_live.py --load N``, ``benchmarks/bench_pipeline.py --load N``)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from ovmap.errors import InputError

# Runs with ``python -I -S``: nothing imported but the standard library's core. Stops at the
# deadline (CLOCK_MONOTONIC, shared by every process on Linux) or as soon as its parent is gone
# (it is re-parented: ``getppid`` changes), so a killed benchmark leaves no spinner behind.
_SPIN = """
import os, sys, time
deadline, parent = float(sys.argv[1]), int(sys.argv[2])
x = 1
while time.monotonic() < deadline and os.getppid() == parent:
    for _ in range(20000):
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
"""


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a running process (Linux ``/proc``; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 2)
    except (OSError, IndexError, ValueError):
        return None


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


@contextmanager
def busy_load(processes: int, max_seconds: float = 900.0) -> Iterator[dict]:
    """Keeps ``processes`` processes busy on arithmetic (one core each) for the ``with`` block.

    Each stops by itself after ``max_seconds`` or when this process dies; all are stopped and
    reaped when the block ends, however it ends. Yields the load's record, filled in on exit:
    ``processes``, ``pids``, ``loadavg_before`` / ``loadavg_after`` (1, 5, 15 minutes, taken
    as the block starts and as it ends, before the spinners stop) and ``cpu_seconds`` (the CPU
    time each spinner got; None where ``/proc`` is missing).

    Raises:
        InputError: ``processes`` < 0 or ``max_seconds`` <= 0.

    Example:
        >>> with busy_load(0) as load:
        ...     pass
        >>> load["processes"], load["pids"]
        (0, [])
    """
    if processes < 0 or max_seconds <= 0:
        raise InputError(
            f"busy_load needs processes >= 0 and max_seconds > 0; got {processes}, {max_seconds}"
        )
    record: dict = {"processes": processes, "pids": [], "loadavg_before": _loadavg()}
    deadline = time.monotonic() + max_seconds
    spinners: list[subprocess.Popen] = []
    try:
        for _ in range(processes):
            spinners.append(
                subprocess.Popen(
                    [sys.executable, "-I", "-S", "-c", _SPIN, repr(deadline), str(os.getpid())],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                )
            )
        record["pids"] = [p.pid for p in spinners]
        yield record
    finally:
        record["loadavg_after"] = _loadavg()
        record["cpu_seconds"] = [_cpu_seconds(p.pid) for p in spinners]
        for p in spinners:
            p.terminate()
        for p in spinners:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
