"""The thread policy: how many CPU threads a job keeps busy (config ``threads``), split between
its compute (torch's intra-op and inter-op pools, numba's) and the frames read ahead.

``threads`` is ``auto`` or a positive number, the job's whole budget:

- ``auto`` for ``ovmap-live`` (and ``bench_live.py``) is ``LIVE_THREADS`` (1): a live mapper's
  per-frame ops are small, and pools sized to every core spin against whatever else the machine
  runs (on 2 busy cores a no-prior ``add`` took 4–7× longer with torch's and numba's default
  pools than with one thread);
- ``auto`` for ``ovmap`` (and ``bench_pipeline.py``) is the cores this process may run on
  (``os.sched_getaffinity``), divided by ``hydra.launcher.n_jobs`` when Hydra's joblib launcher
  runs several jobs side by side (at least 1 each);
- a number is taken as it is, per job.

The read-ahead threads of ``ovmap.pipeline.iter_frame_batches`` (at most
``READ_AHEAD_WORKERS``) count in the budget: they get ``min(READ_AHEAD_WORKERS,
threads - 1)``, the compute the rest (at least 1), so ``threads=1`` reads frames in the calling
thread and ``threads=2`` is one reader beside one compute thread. ``ovmap-live`` reads its frames
in its own loop, so all its budget is compute.

``apply_threads`` sets the pools once per job; torch's inter-op pool can be sized only before
any inter-op work starts, so a later change is refused by torch and warned about once (the run
goes on with the pool it has). numba's count is per calling thread and at most
``numba.config.NUMBA_NUM_THREADS``. open3d's TBB pool (the live mesh's fusion,
``ovmap.ops.tsdf.TSDFMesh``) is capped too, through oneTBB's ``global_control`` entry points
in the ``libtbb.so.12`` open3d ships (``_cap_tbb``; left alone where that library is missing).
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
from typing import NamedTuple

from ovmap.errors import InputError

log = logging.getLogger("ovmap")


def _openmp_first() -> None:
    """numba's threading layer: OpenMP first (the runtime torch's pools and open3d's kernels
    use), then TBB, then its own workqueue. numba's default tries TBB first, and where open3d's
    ``libtbb.so.12`` (oneTBB 2021.5, older than the 2021.6 numba's TBB layer accepts) is already
    loaded it warns and falls back, a ``NumbaWarning`` that warnings-as-errors turns into a
    failure. A layer the user picked (``NUMBA_THREADING_LAYER``) is left alone; set before numba
    starts its pool (this module is imported by the pipeline, the jobs and the tests' conftest)."""
    import numba

    if numba.config.THREADING_LAYER == "default":
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]


_openmp_first()

READ_AHEAD_WORKERS = 2
"""Threads that read (and, for file-based segmenters, segment) frames ahead of the compute, at
most; the thread policy (``threads``) may give fewer."""

LIVE_THREADS = 1
"""``threads=auto`` for a live run: one compute thread (measured in ``benchmarks/README.md``)."""

JOB_KINDS = ("ovmap", "live")


class ThreadBudget(NamedTuple):
    """What ``threads`` resolves to for one job.

    Attributes:
        requested: the config's value (``"auto"`` or the number given).
        job: ``"ovmap"`` or ``"live"``.
        cores: the cores this process may run on.
        n_jobs: the jobs running side by side under Hydra's joblib launcher (1 otherwise).
        total: the threads the job may keep busy (compute + read-ahead).
        compute: torch's intra-op and inter-op pools and numba's.
        read_ahead: frame-reading threads of ``iter_frame_batches``.
    """

    requested: str | int
    job: str
    cores: int
    n_jobs: int
    total: int
    compute: int
    read_ahead: int


class AppliedThreads(NamedTuple):
    """The thread counts in effect after ``apply_threads`` (what torch and numba report)."""

    budget: ThreadBudget
    torch_intra: int
    torch_interop: int
    numba: int
    tbb: int | None = None  # open3d's TBB pool's cap (None: no open3d TBB found)

    def record(self) -> dict:
        """The plain dict a run's ``metrics.json`` or a benchmark's JSON records.

        Example:
            >>> b = resolve_threads(2, "ovmap", cores=4)
            >>> AppliedThreads(b, 1, 1, 1).record()["read_ahead"]
            1
        """
        b = self.budget
        return {
            "threads": b.requested,
            "job": b.job,
            "cores": b.cores,
            "n_jobs": b.n_jobs,
            "total": b.total,
            "compute": b.compute,
            "read_ahead": b.read_ahead,
            "torch_intra_op": self.torch_intra,
            "torch_inter_op": self.torch_interop,
            "numba": self.numba,
            "tbb": self.tbb,
        }


_applied: AppliedThreads | None = None
_warned_interop = False


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` without one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity (macOS)
        return max(1, os.cpu_count() or 1)


def launcher_jobs(cores: int | None = None) -> int:
    """How many jobs Hydra's launcher runs side by side with this one: ``hydra.launcher.n_jobs``
    in a multirun whose launcher has it (joblib; a negative count is joblib's ``cores + 1 +
    n_jobs``), else 1 (a single run, the basic launcher's jobs one after another, no Hydra)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return 1
    hc = HydraConfig.get()
    n_jobs = hc.launcher.get("n_jobs") if hc.launcher is not None else None
    if hc.mode != RunMode.MULTIRUN or n_jobs is None:
        return 1
    n_jobs = int(n_jobs)
    if n_jobs < 0:
        n_jobs = (available_cores() if cores is None else cores) + 1 + n_jobs
    return max(1, n_jobs)


def check_threads(value: object, key: str = "threads") -> str | int:
    """``value`` when it is ``auto`` or a positive int, else an ``InputError`` naming ``key``.

    Example:
        >>> check_threads(4), check_threads("auto")
        (4, 'auto')
    """
    if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return value
    raise InputError(f"{key} must be auto or a positive integer; got {value!r}")


def threads_arg(text: str) -> str | int:
    """An ``argparse`` type for a benchmark's ``--threads``: ``auto`` or a positive number.

    Example:
        >>> threads_arg("auto"), threads_arg("3")
        ('auto', 3)
    """
    import argparse

    value: str | int = int(text) if text.strip().lstrip("+-").isdigit() else text.strip()
    try:
        return check_threads(value, "--threads")
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def resolve_threads(
    value: object, job: str, *, cores: int | None = None, n_jobs: int | None = None
) -> ThreadBudget:
    """The thread budget of one job (the policy of this module's docstring).

    Args:
        value: the config's ``threads``: ``"auto"`` or a positive int.
        job: ``"ovmap"`` (mapping scenes; reads frames ahead) or ``"live"`` (``ovmap-live``).
        cores: the cores to share; None = ``available_cores()``.
        n_jobs: jobs running side by side; None = ``launcher_jobs()``.

    Raises:
        InputError: ``threads`` is neither ``auto`` nor a positive int (naming the key and the
            value), or an unknown job kind.

    Example:
        >>> resolve_threads("auto", "ovmap", cores=8, n_jobs=3)[4:]
        (2, 1, 1)
        >>> resolve_threads("auto", "live", cores=8).total
        1
    """
    value = check_threads(value)
    if job not in JOB_KINDS:
        raise InputError(f"job must be one of {', '.join(JOB_KINDS)}; got {job!r}")
    cores = available_cores() if cores is None else int(cores)
    n_jobs = launcher_jobs(cores) if n_jobs is None else max(1, int(n_jobs))
    if value != "auto":
        total = value
    elif job == "live":
        total = LIVE_THREADS
    else:
        total = max(1, cores // n_jobs)
    read_ahead = 0 if job == "live" else min(READ_AHEAD_WORKERS, total - 1)
    return ThreadBudget(value, job, cores, n_jobs, total, max(1, total - read_ahead), read_ahead)


def apply_threads(budget: ThreadBudget) -> AppliedThreads:
    """Sizes torch's intra-op and inter-op pools, numba's and open3d's TBB pool to
    ``budget.compute`` and the read-ahead to ``budget.read_ahead`` (``read_ahead_workers``);
    returns what is in effect.

    torch refuses a new inter-op size once inter-op work has started or the size was set
    before: then it keeps its pool, warned about once per process.
    """
    global _applied, _warned_interop
    import numba
    import torch

    n = budget.compute
    # numba first: launching its OpenMP pool sets OpenMP's thread count, which torch shares
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(n)
    if torch.get_num_interop_threads() != n:
        try:
            torch.set_num_interop_threads(n)
        except RuntimeError:
            if not _warned_interop:
                log.warning(
                    "threads: torch's inter-op pool keeps %d threads (it is sized once per "
                    "process, before its first use); intra-op and numba use %d",
                    torch.get_num_interop_threads(),
                    n,
                )
                _warned_interop = True
    _applied = AppliedThreads(
        budget,
        torch.get_num_threads(),
        torch.get_num_interop_threads(),
        numba.get_num_threads(),
        _cap_tbb(n),
    )
    return _applied


class _GlobalControl(ctypes.Structure):
    """oneTBB's ``tbb::detail::d1::global_control``: value, a reserved word, the parameter."""

    _fields_ = (("value", ctypes.c_size_t), ("reserved", ctypes.c_void_p), ("param", ctypes.c_int))


_TBB_MAX_ALLOWED_PARALLELISM = 0  # global_control::parameter
_TBB_CREATE = "_ZN3tbb6detail2r16createERNS0_2d114global_controlE"  # r1::create(global_control&)
_TBB_DESTROY = "_ZN3tbb6detail2r17destroyERNS0_2d114global_controlE"
_TBB_ACTIVE = "_ZN3tbb6detail2r127global_control_active_valueEi"
_tbb_control: _GlobalControl | None = None  # alive while it caps TBB (TBB holds its address)


@functools.cache
def _open3d_tbb() -> ctypes.CDLL | None:
    """open3d's ``libtbb.so.12``, loaded (the same library open3d loads later), or None."""
    import importlib.util

    spec = importlib.util.find_spec("open3d")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        path = os.path.join(folder, "libtbb.so.12")
        if os.path.isfile(path):
            try:
                lib = ctypes.CDLL(path)
                getattr(lib, _TBB_CREATE), getattr(lib, _TBB_DESTROY), getattr(lib, _TBB_ACTIVE)
            except (OSError, AttributeError):
                return None
            return lib
    return None


def _cap_tbb(n: int) -> int | None:
    """Caps open3d's TBB pool at ``n`` threads (the caller's included); the cap now in
    effect, or None without open3d's TBB. A cap set before is replaced (TBB keeps the smallest
    of the live ones)."""
    global _tbb_control
    lib = _open3d_tbb()
    if lib is None:
        return None
    _uncap_tbb()
    control = _GlobalControl(n, None, _TBB_MAX_ALLOWED_PARALLELISM)
    getattr(lib, _TBB_CREATE)(ctypes.byref(control))
    _tbb_control = control
    active = getattr(lib, _TBB_ACTIVE)
    active.restype = ctypes.c_size_t
    return int(active(_TBB_MAX_ALLOWED_PARALLELISM))


def _uncap_tbb() -> None:
    """Lifts the cap ``_cap_tbb`` set (TBB's default again: every core)."""
    global _tbb_control
    if _tbb_control is not None:
        getattr(_open3d_tbb(), _TBB_DESTROY)(ctypes.byref(_tbb_control))
        _tbb_control = None


def thread_policy(value: object, job: str, **resolve_kwargs) -> dict:
    """Resolves and applies ``threads`` for ``job`` (``resolve_threads``, ``apply_threads``);
    the record a run keeps (``AppliedThreads.record``)."""
    return apply_threads(resolve_threads(value, job, **resolve_kwargs)).record()


def read_ahead_workers(default: int) -> int:
    """The read-ahead threads the applied policy gives (``default`` when none was applied)."""
    return default if _applied is None else _applied.budget.read_ahead


def applied_threads() -> AppliedThreads | None:
    """What the last ``apply_threads`` in this process set (None before one)."""
    return _applied


class SavedThreads(NamedTuple):
    """This process's thread counts and applied policy, to put back (``restore_threads``)."""

    torch_intra: int
    numba: int
    applied: AppliedThreads | None


def save_threads() -> SavedThreads:
    """The thread counts now (for a test that runs a job and must leave the process as it was).

    torch's count is read before numba's: reading numba's starts its OpenMP pool, which resets
    OpenMP's count (torch's is put back)."""
    import numba
    import torch

    intra = torch.get_num_threads()
    saved = SavedThreads(intra, numba.get_num_threads(), _applied)
    torch.set_num_threads(intra)
    return saved


def restore_threads(saved: SavedThreads) -> None:
    """Puts back what ``save_threads`` saw (torch's inter-op pool excepted: it is sized once;
    open3d's TBB cap as the saved policy left it)."""
    global _applied
    import numba
    import torch

    numba.set_num_threads(saved.numba)
    torch.set_num_threads(saved.torch_intra)
    if saved.applied is None:
        _uncap_tbb()
    elif saved.applied.tbb is not None:
        _cap_tbb(saved.applied.tbb)
    _applied = saved.applied
