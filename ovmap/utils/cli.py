"""What ovmap's command-line tools share: the error line, warnings as log lines, Hydra's errors
reported as ours, and the guarded body of a Hydra main."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from hydra.errors import CompactHydraException
from omegaconf.errors import OmegaConfBaseException
from tqdm.contrib.logging import logging_redirect_tqdm

from eval.errors import EvalInputError
from ovmap.errors import OvmapError
from ovmap.utils.progress import bar_enabled

log = logging.getLogger("ovmap")

Result = TypeVar("Result")


def fail(prog: str, message: str) -> int:
    """Prints ``<prog>: error: <message>`` to stderr (argparse's form) and returns exit code 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


def log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Shows a Python warning as one log line (no source path): ``warnings.showwarning``."""
    name = "" if category is UserWarning else f"{category.__name__}: "
    log.warning("%s%s", name, message)


_OS_HINTS = {
    FileExistsError: " (a file stands where ovmap must make a folder)",
    NotADirectoryError: " (a file stands where ovmap expects a folder)",
}


def os_message(exc: OSError) -> str:
    """``<path>: <what the OS said>`` (+ a hint for a file in the way of a folder)."""
    if not exc.filename:
        return str(exc)
    return f"{exc.filename}: {exc.strerror}{_OS_HINTS.get(type(exc), '')}"


def log_file_message(exc: OSError) -> str:
    """``<run folder>: <what the OS said> (...)`` when Hydra cannot open the run's log file,
    the first file it writes there (a read-only run folder)."""
    if not exc.filename:
        return str(exc)
    log_file = Path(exc.filename)
    return (
        f"{log_file.parent}: {exc.strerror} (cannot write the log file {log_file.name} there; "
        "give a folder you can write to: hydra.run.dir=...)"
    )


def guarded_main(prog: str, body: Callable[[], Result]) -> Result:
    """Runs a Hydra main's ``body`` as every ovmap command does: log lines above the progress
    bars on a terminal, warnings as log lines, and a user's bad input (``OvmapError``,
    ``EvalInputError``) or a disk problem (``OSError``) as ``<prog>: error: ...`` with exit
    status 2 instead of a traceback."""
    redirect = logging_redirect_tqdm() if bar_enabled() else contextlib.nullcontext()
    with warnings.catch_warnings(), redirect:
        warnings.showwarning = log_warning
        try:
            return body()
        except (OvmapError, EvalInputError) as exc:  # a user's input is wrong: no traceback
            sys.exit(fail(prog, str(exc)))
        except OSError as exc:  # a disk or permission problem, with its path
            sys.exit(fail(prog, os_message(exc)))


def report_hydra_errors() -> None:
    """Hydra's own errors (composing the config: an unknown option, a typo'd key, a wrong type;
    making the run folder, opening its log file) come out as ``ovmap: error: ...`` with exit
    status 2, like ours.

    Hydra reports them through ``hydra._internal.utils.run_and_report`` (a private function,
    hence the guard: without it Hydra's own report stays); ``HYDRA_FULL_ERROR=1`` still shows
    the traceback, and any other exception keeps Hydra's report (a bug, not bad input).
    """
    from hydra._internal import utils as hydra_utils

    original = getattr(hydra_utils, "run_and_report", None)
    if original is None or getattr(original, "ovmap_wrapped", False):
        return

    def run_and_report(func):
        def guarded():
            try:
                return func()
            except (CompactHydraException, OmegaConfBaseException) as exc:
                if os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                text = str(exc).strip()
                if isinstance(exc.__cause__, OmegaConfBaseException):
                    text += "\n" + str(exc.__cause__).strip()
                sys.exit(fail("ovmap", text))
            except OSError as exc:
                sys.exit(fail("ovmap", os_message(exc)))
            except ValueError as exc:  # logging could not open the run's log file
                cause = exc.__cause__
                if not isinstance(cause, OSError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                sys.exit(fail("ovmap", log_file_message(cause)))

        return original(guarded)

    run_and_report.ovmap_wrapped = True
    hydra_utils.run_and_report = run_and_report
