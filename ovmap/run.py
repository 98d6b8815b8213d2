"""The `ovmap` entry point: compose (Hydra) → build the job → map every scene → evaluate → write
the run folder; the job's steps live in ``ovmap.job``."""

from __future__ import annotations

import contextlib
import difflib
import itertools
import logging
import os
import sys
import warnings
from pathlib import Path

import hydra
import torch
import yaml
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException
from tqdm.contrib.logging import logging_redirect_tqdm

from eval import evaluate, get_benchmark
from eval.errors import EvalInputError
from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError, OvmapError
from ovmap.job import build, build_job, eval_scene_of, run_scenes, shard_scenes
from ovmap.run_folder import RunFolder
from ovmap.utils.cli import fail
from ovmap.utils.progress import bar_enabled

__all__ = ["build", "eval_scene_of", "main", "run", "shard_scenes"]

log = logging.getLogger("ovmap")


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> float:
    """Runs the job described by ``cfg`` and returns the headline metric (AP) for sweepers.

    Builds the job (``ovmap.job.build_job``), opens the run folder, then maps the scenes one by
    one (``ovmap.job.run_scene``: load → resume or map → embed → label → write → record) while
    the evaluator scores them as they come; writes ``metrics.json`` last.

    A failed run leaves the folder as it found it but for the scenes it completed
    (``RunFolder.abandon``).

    Args:
        cfg: the composed config (``conf/config.yaml`` and overrides).
        out_dir: run folder; None = Hydra's run folder of the current job.

    Raises:
        InputError: an unknown top-level key, a config or input error (before anything is
            written when the config alone shows it).
    """
    check_top_level_keys(cfg)
    torch.manual_seed(int(cfg.seed))
    out = Path(out_dir) if out_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    bench_dir = Path(cfg.benchmark_dir) if cfg.benchmark_dir else out / "benchmark"
    benchmark = get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)
    job = build_job(cfg)  # every config error comes before the run folder is touched
    rf = RunFolder(out, bench_dir)
    rf.start(cfg, force=bool(cfg.force))
    try:
        return _run_job(job, rf, benchmark, out)
    except BaseException:  # a data error, a full disk, Ctrl-C: the fixed rerun must just run
        rf.abandon()
        raise


def _run_job(job, rf: RunFolder, benchmark, out: Path) -> float:
    """Maps and scores every scene into the started run folder; writes ``metrics.json``."""
    timings: dict[str, float] = {}
    scored = run_scenes(job, rf, timings)
    first = next(scored, None)  # maps scene by scene; evaluation streams behind it
    run_info = {"config_key": job.config_key, "scenes": job.names, "threads": job.threads}
    if first is None:  # the generator ran every scene and none had ground truth
        log.warning("no scene of this dataset has ground truth: maps written, nothing scored")
        rf.finish({"benchmark": None, **run_info, "scene_seconds": timings})
        print(f"run folder: {out}")
        return float("nan")
    result = evaluate(itertools.chain([first], scored), benchmark)
    metrics = {**result.to_dict(), **run_info, "scene_seconds": timings}
    rf.finish(metrics)
    print(result.table())
    print(f"run folder: {out}")
    ap = metrics.get("ap")
    return float("nan") if ap is None else float(ap)


def valid_top_level_keys() -> set[str]:
    """The keys a composed ``ovmap`` config may have at its top: ``conf/config.yaml``'s own,
    its config groups (every folder of ``conf/``) and what the experiment files set."""
    keys = {p.name for p in CONF_DIR.iterdir() if p.is_dir()}
    for path in [CONF_DIR / "config.yaml", *sorted((CONF_DIR / "experiment").glob("*.yaml"))]:
        node = yaml.safe_load(path.read_text()) or {}
        keys |= {str(k) for k in node if k != "defaults"}
    return keys


def check_top_level_keys(cfg: DictConfig) -> None:
    """Refuses a top-level key no config declares (``+export_benchmarks=true``): the root
    config has no schema, so Hydra's ``+`` adds any key.

    Raises:
        InputError: naming the key and the closest valid one.
    """
    valid = valid_top_level_keys()
    for key in cfg:
        if str(key) not in valid:
            close = difflib.get_close_matches(str(key), sorted(valid), n=1)
            hint = f"; did you mean {close[0]}?" if close else ""
            raise InputError(f"unknown top-level config key {key!r}{hint}")


register_configs()


def _log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Shows a Python warning as one log line (no source path)."""
    name = "" if category is UserWarning else f"{category.__name__}: "
    log.warning("%s%s", name, message)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> float:
    # On a terminal, log lines are written above the progress bars instead of through them.
    redirect = logging_redirect_tqdm() if bar_enabled() else contextlib.nullcontext()
    with warnings.catch_warnings(), redirect:
        warnings.showwarning = _log_warning
        try:
            return run(cfg)
        except (OvmapError, EvalInputError) as exc:  # a user's input is wrong: no traceback
            sys.exit(fail("ovmap", str(exc)))
        except OSError as exc:  # a disk or permission problem, with its path
            sys.exit(fail("ovmap", _os_message(exc)))


_OS_HINTS = {
    FileExistsError: " (a file stands where ovmap must make a folder)",
    NotADirectoryError: " (a file stands where ovmap expects a folder)",
}


def _os_message(exc: OSError) -> str:
    """``<path>: <what the OS said>`` (+ a hint for a file in the way of a folder)."""
    if not exc.filename:
        return str(exc)
    return f"{exc.filename}: {exc.strerror}{_OS_HINTS.get(type(exc), '')}"


def _log_file_message(exc: OSError) -> str:
    """``<run folder>: <what the OS said> (...)`` when Hydra cannot open the run's log file,
    the first file it writes there (a read-only run folder)."""
    if not exc.filename:
        return str(exc)
    log_file = Path(exc.filename)
    return (
        f"{log_file.parent}: {exc.strerror} (cannot write the log file {log_file.name} there; "
        "give a folder you can write to: hydra.run.dir=...)"
    )


def _report_hydra_errors() -> None:
    """Hydra's own errors (composing the config: an unknown option, a typo'd key, a wrong type;
    making the run folder, opening its log file) come out as ``ovmap: error: ...`` with exit status 2, like ours.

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
                sys.exit(fail("ovmap", _os_message(exc)))
            except ValueError as exc:  # logging could not open the run's log file
                cause = exc.__cause__
                if not isinstance(cause, OSError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                sys.exit(fail("ovmap", _log_file_message(cause)))

        return original(guarded)

    run_and_report.ovmap_wrapped = True
    hydra_utils.run_and_report = run_and_report


def main() -> None:
    """Console entry point `ovmap` (Hydra parses the command line)."""
    if not CONF_DIR.is_dir():
        raise InputError(
            f"ovmap's Hydra configs are missing (looked in {CONF_DIR}); "
            "install the project with `pip install -e .` from its clone"
        )
    _report_hydra_errors()
    _hydra_main()


if __name__ == "__main__":
    main()
