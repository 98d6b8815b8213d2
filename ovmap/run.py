"""The `ovmap` main job: compose → instantiate → map every scene → evaluate → write run folder."""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from eval import EvalScene, evaluate, get_benchmark
from eval.io import write_ids_txt
from ovmap.config import CONF_DIR, register_configs
from ovmap.data.base import Dataset
from ovmap.errors import InputError, OvmapError
from ovmap.export import export_benchmark, export_ply
from ovmap.map import InstanceMap
from ovmap.ops.geometry import vertex_normals
from ovmap.query import text_encoder_for
from ovmap.segment2d.cache import CachingSegmenter
from ovmap.semantic import semantic_labels
from ovmap.utils.cli import fail
from ovmap.utils.io import write_json_atomic, write_text_atomic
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


_IO_KEYS = (
    "save_maps",
    "pictures",
    "export_benchmark",
    "export_ply",
    "force",
    "shard",
    "num_shards",
    "cache_dir",
    "benchmark_dir",
    "hydra",
)


def config_key(cfg: DictConfig) -> str:
    """A hash of everything in the config that changes a scene's instance map (not I/O flags)."""
    resolved = OmegaConf.to_container(cfg, resolve=True)
    core = {k: v for k, v in resolved.items() if k not in _IO_KEYS}
    return hashlib.sha1(json.dumps(core, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


def _complete_map(path: Path, key: str, bench: Path | None) -> InstanceMap | None:
    """The saved map of a finished scene when it was made by this config, else None."""
    if not path.is_file() or (bench is not None and not bench.is_file()):
        return None
    try:
        imap = InstanceMap.load(path)
    except InputError as exc:
        log.warning("ignoring unreadable saved map (%s); recomputing", exc)
        return None
    if imap.provenance.get("config_key") != key:
        log.info("%s: saved map was made by another config; recomputing", path.name)
        return None
    return imap


def _map_scenes(cfg: DictConfig, dataset: Dataset, out: Path, timings: dict) -> Iterator[EvalScene]:
    segmenter = instantiate(cfg.segmenter)
    if cfg.cache_dir and segmenter.cacheable:
        segmenter = CachingSegmenter(segmenter, cfg.cache_dir)
    pipeline = instantiate(cfg.pipeline)
    embedder = instantiate(cfg.embed) if cfg.embed and "_target_" in cfg.embed else None
    semantic = cfg.eval.benchmark != "class_agnostic"
    text_encoder = embedder.encoder if embedder is not None else None
    resolved = OmegaConf.to_container(cfg, resolve=True)
    key = config_key(cfg)
    bench_dir = Path(cfg.benchmark_dir) if cfg.benchmark_dir else out / "benchmark"
    names = shard_scenes(dataset.scene_names(), int(cfg.shard), int(cfg.num_shards))
    for i, name in enumerate(names, 1):
        log.info("scene %d/%d: %s", i, len(names), name)
        t0 = time.perf_counter()
        scene = dataset.load_scene(name)
        map_path = out / "maps" / f"{name}.npz"
        bench_txt = bench_dir / f"{name}.txt" if cfg.export_benchmark else None
        imap = None if cfg.force or not cfg.save_maps else _complete_map(map_path, key, bench_txt)
        skipped = imap is not None
        if skipped:
            log.info("%s: outputs complete, skipped (force=true recomputes)", name)
        else:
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
            # The map is written last: its presence marks the scene's outputs complete.
            if cfg.export_benchmark:
                export_benchmark(
                    imap, bench_dir, label_ids=label_ids, uniform_scores=cfg.eval.uniform_scores
                )
                if scene.gt is not None:  # so `ovmap-eval --pred-dir B --gt-dir B/gt` scores it
                    write_ids_txt(bench_dir / "gt" / f"{name}.txt", scene.gt.instance_ids.numpy())
            if cfg.export_ply:
                export_ply(imap, out / "ply" / f"{name}.ply", faces=scene.faces)
            if cfg.pictures:
                gt = scene.gt.instance_ids if scene.gt is not None else None
                normals = (
                    vertex_normals(scene.points, scene.faces) if scene.faces is not None else None
                )
                save_instance_picture(
                    out / "pictures" / f"{name}.png",
                    imap.points,
                    imap.point_instance,
                    gt,
                    title=name,
                    normals=normals,
                )
            if cfg.save_maps:
                imap.save(map_path)
        timings[name] = round(time.perf_counter() - t0, 3)
        log.info("%s: %d instances in %.1f s", name, imap.num_instances, timings[name])
        if scene.gt is not None:
            yield eval_scene_of(imap, scene.gt.instance_ids, cfg.eval.uniform_scores, label_ids)


def run(cfg: DictConfig, out_dir: str | Path | None = None) -> float:
    """Runs the job described by ``cfg`` and returns the headline metric (AP) for sweepers.

    Args:
        cfg: the composed config (``conf/config.yaml`` and overrides).
        out_dir: run folder; None = Hydra's run folder of the current job.
    """
    torch.manual_seed(int(cfg.seed))
    out = Path(out_dir) if out_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    write_text_atomic(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    dataset: Dataset = instantiate(cfg.dataset)
    benchmark = get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)
    timings: dict[str, float] = {}
    scored = _map_scenes(cfg, dataset, out, timings)
    first = next(scored, None)  # maps scene by scene; evaluation streams behind it
    if first is None:  # the generator ran every scene and none had ground truth
        log.warning("no scene of this dataset has ground truth: maps written, nothing scored")
        write_json_atomic(out / "metrics.json", {"benchmark": None, "scene_seconds": timings})
        print(f"run folder: {out}")
        return float("nan")
    result = evaluate(itertools.chain([first], scored), benchmark)
    metrics = {**result.to_dict(), "scene_seconds": timings}
    write_json_atomic(out / "metrics.json", metrics)
    print(result.table())
    print(f"run folder: {out}")
    ap = metrics.get("ap")
    return float("nan") if ap is None else float(ap)


register_configs()


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _hydra_main(cfg: DictConfig) -> float:
    try:
        return run(cfg)
    except OvmapError as exc:  # a user's input is wrong: say so plainly, no traceback
        log.error("%s", exc)
        sys.exit(fail("ovmap", str(exc)))


def main() -> None:
    """Console entry point `ovmap` (Hydra parses the command line)."""
    if not CONF_DIR.is_dir():
        raise InputError(
            f"ovmap's Hydra configs are missing (looked in {CONF_DIR}); "
            "install the project with `pip install -e .` from its clone"
        )
    _hydra_main()


if __name__ == "__main__":
    main()
