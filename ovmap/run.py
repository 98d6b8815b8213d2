"""The `ovmap` main job: compose → instantiate → map every scene → evaluate → write run folder."""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException, InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from tqdm.contrib.logging import logging_redirect_tqdm

from eval import EvalScene, evaluate, get_benchmark
from eval.errors import EvalInputError
from eval.io import write_ids_txt
from ovmap.caches import cache_depth_of, cached_segmenter
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.base import Dataset
from ovmap.data.checks import check_cameras
from ovmap.errors import InputError, OvmapError
from ovmap.export import export_benchmark, export_ply
from ovmap.map import InstanceMap
from ovmap.ops.geometry import vertex_normals
from ovmap.query import text_encoder_for
from ovmap.run_folder import RunFolder, SceneOutputs, config_key, listed_masks
from ovmap.segment2d.base import Segmenter
from ovmap.semantic import semantic_labels
from ovmap.utils.cli import fail
from ovmap.utils.progress import bar_enabled, progress
from ovmap.viz import save_instance_picture

log = logging.getLogger("ovmap")


def eval_scene_of(
    imap: InstanceMap,
    gt_ids: torch.Tensor,
    uniform_scores: bool,
    labels: torch.Tensor | None = None,
) -> EvalScene:
    """The evaluator's view of a map: one prediction per instance.

    ``labels`` (K,) are benchmark class ids (semantic evaluation); None = 0 for every instance,
    which the class-agnostic benchmark relabels anyway.
    """
    k = imap.num_instances
    scores = torch.ones(k) if uniform_scores else imap.scores
    labels = torch.zeros(k, dtype=torch.int64) if labels is None else labels
    return EvalScene.from_instance_ids(
        imap.scene_name,
        gt_ids.numpy(),
        imap.point_instance.numpy(),
        labels=labels.numpy(),
        scores=scores.numpy(),
    )


def shard_scenes(names: list[str], shard: int, num_shards: int) -> list[str]:
    """Scene names of one shard (``names[shard::num_shards]``), for multirun jobs over a split.

    Example:
        >>> shard_scenes(["a", "b", "c", "d", "e"], 1, 2)
        ['b', 'd']
    """
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise InputError(
            f"shard must be in 0..num_shards-1 with num_shards >= 1; got {shard}/{num_shards}"
        )
    return names[shard::num_shards]


def _load_trusted(rf: RunFolder, name: str, key: str, kinds: list[str], map_path: Path):
    """The saved map of a scene whose outputs this config finished, else None (with why)."""
    ok, why = rf.trusted(name, key, kinds)
    if not ok:
        if rf.manifest_path(name).is_file() or map_path.is_file():
            log.info("%s: saved outputs not trusted (%s); recomputing", name, why)
        return None
    try:
        return InstanceMap.load(map_path)
    except InputError as exc:
        log.warning("%s: unreadable saved map (%s); recomputing", name, exc)
        return None


def _write_outputs(
    cfg: DictConfig, imap: InstanceMap, scene, out: Path, bench_dir: Path, label_ids
) -> SceneOutputs:
    """Writes a scene's benchmark files, PLY, picture and map (each atomically)."""
    name = imap.scene_name
    outputs = SceneOutputs(name)
    if cfg.export_benchmark:
        outputs.kinds["benchmark"] = listing = export_benchmark(
            imap, bench_dir, label_ids=label_ids, uniform_scores=cfg.eval.uniform_scores
        )
        outputs.masks = listed_masks(listing)
        if scene.gt is not None:  # so `ovmap-eval --pred-dir B --gt-dir B/gt` scores it
            gt_txt = bench_dir / "gt" / f"{name}.txt"
            write_ids_txt(gt_txt, scene.gt.instance_ids.numpy())
            outputs.kinds["gt"] = gt_txt
    if cfg.export_ply:
        outputs.kinds["ply"] = export_ply(imap, out / "ply" / f"{name}.ply", faces=scene.faces)
    if cfg.pictures:
        gt = scene.gt.instance_ids if scene.gt is not None else None
        normals = vertex_normals(scene.points, scene.faces) if scene.faces is not None else None
        picture = out / "pictures" / f"{name}.png"
        save_instance_picture(
            picture, imap.points, imap.point_instance, gt, title=name, normals=normals
        )
        outputs.kinds["picture"] = picture
    if cfg.save_maps:
        outputs.kinds["map"] = imap.save(out / "maps" / f"{name}.npz")
    return outputs


def _wanted_kinds(cfg: DictConfig) -> list[str]:
    flags = {"map": True, "benchmark": cfg.export_benchmark, "ply": cfg.export_ply}
    return [k for k, on in (flags | {"picture": cfg.pictures}).items() if on]


@dataclass
class _Job:
    """What ``run`` builds from the config before it touches the run folder."""

    dataset: Dataset
    segmenter: Segmenter
    pipeline: object
    embedder: object | None
    names: list[str]


def _build_job(cfg: DictConfig) -> _Job:
    dataset: Dataset = build(cfg.dataset, "dataset")
    names = shard_scenes(dataset.scene_names(), int(cfg.shard), int(cfg.num_shards))
    # The caches (2D masks, synthetic depth) are wrappers around the stages, switched on here.
    segmenter = cached_segmenter(build(cfg.segmenter, "segmenter"), cfg.cache_dir)
    pipeline = cache_depth_of(build(cfg.pipeline, "pipeline"))
    embedder = build(cfg.embed, "embed") if cfg.embed and "_target_" in cfg.embed else None
    return _Job(dataset, segmenter, pipeline, embedder, names)


def _map_scenes(cfg: DictConfig, job: _Job, rf: RunFolder, timings: dict) -> Iterator[EvalScene]:
    out, bench_dir = rf.root, rf.bench_dir
    dataset, segmenter, pipeline, embedder, names = (
        job.dataset,
        job.segmenter,
        job.pipeline,
        job.embedder,
        job.names,
    )
    semantic = cfg.eval.benchmark != "class_agnostic"
    text_encoder = embedder.encoder if embedder is not None else None
    resolved = OmegaConf.to_container(cfg, resolve=True)
    key = config_key(cfg)
    kinds = _wanted_kinds(cfg)
    for i, name in enumerate(progress(names, desc="scenes", unit="scene"), 1):
        log.info("scene %d/%d: %s", i, len(names), name)
        t0 = time.perf_counter()
        scene = dataset.load_scene(name)
        check_cameras(scene.frames, f"scene {name}")
        map_path = out / "maps" / f"{name}.npz"
        resumable = cfg.save_maps and not cfg.force
        imap = _load_trusted(rf, name, key, kinds, map_path) if resumable else None
        skipped = imap is not None
        if skipped:
            log.info("%s: outputs complete, skipped (force=true recomputes)", name)
        else:
            rf.forget(name)  # manifest first: a killed run leaves nothing that looks complete
            imap = pipeline.run(scene, segmenter)
            imap.config = resolved
            imap.provenance["config_key"] = key
            if embedder is not None:
                t_embed = time.perf_counter()
                imap.features = embedder(imap, scene, segmenter)
                imap.provenance["stage_seconds"]["embed"] = round(time.perf_counter() - t_embed, 4)
        label_ids = None
        if semantic:  # zero-shot classes from the instances' CLIP features
            if text_encoder is None:
                text_encoder = text_encoder_for(imap.config)
            label_ids, _ = semantic_labels(
                imap, cfg.eval.benchmark, text_encoder, template=cfg.eval.template
            )
        if not skipped:
            outputs = _write_outputs(cfg, imap, scene, out, bench_dir, label_ids)
            rf.record(outputs, key)  # written last: the scene's outputs are complete
        timings[name] = round(time.perf_counter() - t0, 3)
        log.info("%s: %d instances in %.1f s", name, imap.num_instances, timings[name])
        if scene.gt is not None:
            yield eval_scene_of(imap, scene.gt.instance_ids, cfg.eval.uniform_scores, label_ids)


def build(node: DictConfig, what: str):
    """Instantiates a config node; an ovmap error raised while Hydra builds it comes out as
    itself (not wrapped in Hydra's ``InstantiationException``)."""
    try:
        return instantiate(node)
    except InstantiationException as exc:
        cause = exc.__cause__
        if isinstance(cause, OvmapError):
            raise cause from None
        target = node.get("_target_", "?") if isinstance(node, DictConfig) else "?"
        raise InputError(f"cannot build the {what} ({target}): {cause or exc}") from None


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> float:
    """Runs the job described by ``cfg`` and returns the headline metric (AP) for sweepers.

    Args:
        cfg: the composed config (``conf/config.yaml`` and overrides).
        out_dir: run folder; None = Hydra's run folder of the current job.
    """
    torch.manual_seed(int(cfg.seed))
    out = Path(out_dir) if out_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    bench_dir = Path(cfg.benchmark_dir) if cfg.benchmark_dir else out / "benchmark"
    benchmark = get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)
    job = _build_job(cfg)  # every config error comes before the run folder is touched
    rf = RunFolder(out, bench_dir)
    rf.start(cfg, force=bool(cfg.force))
    timings: dict[str, float] = {}
    scored = _map_scenes(cfg, job, rf, timings)
    first = next(scored, None)  # maps scene by scene; evaluation streams behind it
    run_info = {"config_key": config_key(cfg), "scenes": job.names}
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


def _report_hydra_errors() -> None:
    """Hydra's own errors (composing the config: an unknown option, a typo'd key, a wrong type;
    making the run folder) come out as ``ovmap: error: ...`` with exit status 2, like ours.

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
