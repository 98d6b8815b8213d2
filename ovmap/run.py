"""The `ovmap` entry point: compose (Hydra) → build the job → map every scene → evaluate → write
the run folder; the job's steps live in ``ovmap.job``."""

from __future__ import annotations

import difflib
import itertools
import logging
from pathlib import Path

import hydra
import torch
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from eval import evaluate, get_benchmark
from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.job import build_job, run_scenes
from ovmap.run_folder import RunFolder
from ovmap.utils.cli import guarded_main, report_hydra_errors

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


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> float:
    return guarded_main("ovmap", lambda: run(cfg))


def main() -> None:
    """Console entry point `ovmap` (Hydra parses the command line)."""
    if not CONF_DIR.is_dir():
        raise InputError(
            f"ovmap's Hydra configs are missing (looked in {CONF_DIR}); "
            "install the project with `pip install -e .` from its clone"
        )
    report_hydra_errors()
    _hydra_main()


if __name__ == "__main__":
    main()
