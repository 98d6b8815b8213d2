"""The main job's steps: build the job from the config, then each scene in turn goes
load (+ check) → resume or map → embed → label → write outputs → record its manifest → score.

``ovmap.run.run`` strings them together (``run_scenes``) and streams the scores into the
evaluator; each step is a small function (or, for labels, an object) testable alone. Which
scenes a resumed run trusts is decided in one place, ``ovmap.run_folder.RunFolder``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from omegaconf import DictConfig, OmegaConf

from eval import EvalScene
from eval.io import write_ids_txt
from ovmap.caches import cache_depth_of, cached_segmenter
from ovmap.compare import agnostic_base
from ovmap.config import build, check_composed
from ovmap.data.base import Dataset
from ovmap.data.checks import check_cameras
from ovmap.data.types import Scene
from ovmap.errors import InputError
from ovmap.export import export_benchmark, export_ply
from ovmap.map import InstanceMap
from ovmap.ops.geometry import vertex_normals
from ovmap.pipeline import Pipeline
from ovmap.query import text_encoder_for
from ovmap.run_folder import RunFolder, SceneOutputs, config_key, listed_masks
from ovmap.segment2d.base import Segmenter
from ovmap.semantic import SEMANTIC_SCORES, semantic_labels, semantic_scores
from ovmap.utils.device import resolve_device
from ovmap.utils.progress import progress
from ovmap.utils.threads import thread_policy
from ovmap.viz import save_instance_picture

log = logging.getLogger("ovmap")


# ----- building the job ------------------------------------------------------------------------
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


def check_scene_names(names: list[str], benchmark: bool) -> None:
    """Refuses scene names that cannot name the scene's files in the run folder.

    Args:
        names: the scenes of the job.
        benchmark: whether the run writes ScanNet benchmark files, whose lists name a mask
            file by one whitespace-free word (so a name with a space cannot be written there).

    Raises:
        InputError: naming the scene (a path separator, ``..``, a leading dot, or a space
            with ``export_benchmark=true``).

    Example:
        >>> check_scene_names(["scene0000_00", "living room"], benchmark=False)
    """
    for name in names:
        if not name or "/" in name or "\\" in name or name.startswith(".") or "\0" in name:
            raise InputError(
                f"scene name {name!r} cannot name its files (empty, a path separator or a "
                "leading dot); rename the scene or pick others with dataset.scenes=[...]"
            )
        if benchmark and any(c.isspace() for c in name):
            raise InputError(
                f"scene name {name!r} has a space, which the ScanNet benchmark files "
                "(export_benchmark=true) cannot hold; rename the scene or set "
                "export_benchmark=false"
            )


@dataclass(frozen=True)
class OutputFlags:
    """Which files each scene gets (the top-level flags) and how its predictions are scored.

    Example:
        >>> OutputFlags(save_maps=True, pictures=False, export_benchmark=True).kinds()
        ['map', 'benchmark']
    """

    save_maps: bool = True
    pictures: bool = True
    export_benchmark: bool = False
    export_ply: bool = False
    uniform_scores: bool = True  # every prediction scores 1.0 (``eval.uniform_scores``)
    agnostic_base: str = "scannet200"  # the pictures' error colours: classes that count as GT

    @classmethod
    def of(cls, cfg: DictConfig) -> OutputFlags:
        return cls(
            save_maps=bool(cfg.save_maps),
            pictures=bool(cfg.pictures),
            export_benchmark=bool(cfg.export_benchmark),
            export_ply=bool(cfg.export_ply),
            uniform_scores=bool(cfg.eval.uniform_scores),
            agnostic_base=agnostic_base({"eval": OmegaConf.to_container(cfg.eval, resolve=True)}),
        )

    def kinds(self) -> list[str]:
        """The kinds of output a scene's manifest must list for a resumed run to trust it."""
        flags = {
            "map": True,
            "benchmark": self.export_benchmark,
            "ply": self.export_ply,
            "picture": self.pictures,
        }
        return [k for k, on in flags.items() if on]


class SemanticPrediction(NamedTuple):
    """A map's instances as a semantic benchmark's predictions (``Labeller``).

    Attributes:
        label_ids: (K,) int64 benchmark class id of each instance (-1 without a feature).
        scores: (K,) float32 what each prediction is ranked by (``eval.semantic_score``) when
            the run does not score every prediction 1.0.
    """

    label_ids: torch.Tensor
    scores: torch.Tensor


class Labeller:
    """Zero-shot benchmark class ids of a map's instances, from their CLIP features, and the
    scores their predictions rank by.

    The class-agnostic benchmark needs none (``__call__`` gives None). A semantic one needs the
    text encoder of the CLIP model that made the features: the embed stage's, or, for maps
    made earlier (a resumed run with ``embed=none``), the one the first map's config names.

    Args:
        benchmark: ``class_agnostic``, ``scannet200`` or ``replica`` (``eval.benchmark``).
        template: CLIP prompt, ``{}`` where the class name goes (``eval.template``).
        encoder: the text encoder; None = built from the first map's config when needed.
        semantic_score: ``instance``, ``similarity`` or ``product``
            (``ovmap.semantic.semantic_scores``; ``eval.semantic_score``).
    """

    def __init__(self, benchmark: str, template: str, encoder=None, semantic_score="instance"):
        if semantic_score not in SEMANTIC_SCORES:
            raise InputError(
                f"eval.semantic_score must be one of {', '.join(SEMANTIC_SCORES)}; "
                f"got {semantic_score!r}"
            )
        self.benchmark = benchmark
        self.template = template
        self.encoder = encoder
        self.semantic_score = semantic_score

    @property
    def semantic(self) -> bool:
        return self.benchmark != "class_agnostic"

    def __call__(self, imap: InstanceMap) -> SemanticPrediction | None:
        """The map's instances' class ids and ranking scores, or None (class-agnostic)."""
        if not self.semantic:
            return None
        if self.encoder is None:
            self.encoder = text_encoder_for(imap.config)
        label_ids, similarity = semantic_labels(
            imap, self.benchmark, self.encoder, template=self.template
        )
        scores = semantic_scores(imap.scores, similarity, self.semantic_score)
        return SemanticPrediction(label_ids, scores)


@dataclass
class Job:
    """What ``run`` builds from the config before it touches the run folder.

    Attributes:
        dataset: where the scenes come from.
        segmenter: the 2D mask source (wrapped in its cache when ``cache_dir`` is set).
        pipeline: makes a scene's map: ``pipeline.run(scene, segmenter)`` (its depth stage
            wrapped in its cache when ``depth.cache_dir`` is set).
        embedder: gives the map's instances CLIP features (``embedder(imap, scene,
            segmenter)``); None = ``embed=none``.
        names: this shard's scenes, in order.
        config: the resolved config each new map records.
        config_key: the hash of what in the config changes a map (``run_folder.config_key``).
        outputs: which files each scene gets.
        labeller: the instances' class ids for a semantic benchmark.
        resume: whether saved outputs may be trusted (``save_maps`` and not ``force``).
        threads: the thread counts the job runs with (``ovmap.utils.threads``; its
            ``metrics.json`` and each new map's provenance record them).
    """

    dataset: Dataset
    segmenter: Segmenter
    pipeline: Pipeline
    embedder: object | None
    names: list[str]
    config: dict
    config_key: str
    outputs: OutputFlags
    labeller: Labeller
    resume: bool
    threads: dict = field(default_factory=dict)


def build_job(cfg: DictConfig) -> Job:
    """Builds every part of the job, so a config error comes before any file is written:
    the device (``device=cuda`` without a GPU), every dataset and stage setting, the scene
    names (``check_scene_names``), ``threads``. The thread policy is applied here, before
    anything runs (``ovmap.utils.threads``: ``threads=auto`` is the cores, shared among the
    joblib launcher's ``n_jobs``).

    The caches are wrappers around their stages and are switched on here, the one place:
    2D masks under ``cache_dir``, synthetic depth under ``depth.cache_dir`` (``ovmap.caches``).
    """
    check_composed(cfg)  # every declared bound and choice, naming its key, before any build
    resolve_device(cfg.get("device"))  # device=cuda without a GPU fails here, not mid-scene
    threads = thread_policy(cfg.get("threads", "auto"), "ovmap")
    dataset: Dataset = build(cfg.dataset, "dataset")
    names = shard_scenes(dataset.scene_names(), int(cfg.shard), int(cfg.num_shards))
    check_scene_names(names, benchmark=bool(cfg.export_benchmark))
    segmenter = cached_segmenter(build(cfg.segmenter, "segmenter"), cfg.cache_dir)
    pipeline = cache_depth_of(build(cfg.pipeline, "pipeline"))
    if not isinstance(pipeline, Pipeline):
        raise InputError(
            f"pipeline: {type(pipeline).__name__} is no ovmap.pipeline.Pipeline (run(scene, segmenter), "
            "device, score_method); the pipeline "
            "config must build one (ovmap.pipeline.OVMapPipeline, SAM3DPipeline, ...)"
        )
    resolve_device(pipeline.device)
    embedder = build(cfg.embed, "embed") if cfg.embed and "_target_" in cfg.embed else None
    outputs = OutputFlags.of(cfg)
    method = pipeline.score_method
    if outputs.uniform_scores and method not in (None, "uniform", "eq5"):
        log.warning(
            "score.method=%s gives every instance a confidence, but eval.uniform_scores=true scores every "
            "prediction 1.0 (the paper's evaluation): add eval.uniform_scores=false to rank by it",
            method,
        )
    encoder = embedder.encoder if embedder is not None else None
    return Job(
        dataset=dataset,
        segmenter=segmenter,
        pipeline=pipeline,
        embedder=embedder,
        names=names,
        config=OmegaConf.to_container(cfg, resolve=True),
        config_key=config_key(cfg),
        outputs=outputs,
        labeller=Labeller(
            cfg.eval.benchmark, cfg.eval.template, encoder, str(cfg.eval.semantic_score)
        ),
        resume=outputs.save_maps and not bool(cfg.force),
        threads=threads,
    )


# ----- the steps of one scene, in order --------------------------------------------------------
def load_scene(dataset: Dataset, name: str) -> Scene:
    """Loads a scene and checks its cameras (``InputError`` naming the scene)."""
    scene = dataset.load_scene(name)
    check_cameras(scene.frames, f"scene {name}")
    return scene


def resume_scene(job: Job, rf: RunFolder, name: str) -> InstanceMap | None:
    """The scene's saved map when this config finished its outputs (``RunFolder.trusted_map``),
    else None: the scene is mapped again."""
    if not job.resume:
        return None
    imap = rf.trusted_map(name, job.config_key, job.outputs.kinds())
    if imap is not None:
        log.info("%s: outputs complete, skipped (force=true recomputes)", name)
    return imap


def map_scene(job: Job, rf: RunFolder, scene: Scene) -> InstanceMap:
    """Forgets the scene's old outputs and, when it writes benchmark files, takes the
    scene's ownership in the benchmark folder (``RunFolder.claim_bench``), then maps it; the
    map records the config."""
    rf.forget(scene.name)  # manifest first: a killed run leaves nothing that looks complete
    if job.outputs.export_benchmark:
        rf.claim_bench(scene.name)  # before the mapping: a shared benchmark folder fails now
    imap = job.pipeline.run(scene, job.segmenter)
    imap.config = job.config
    imap.provenance["config_key"] = job.config_key
    if job.threads:
        imap.provenance["threads"] = job.threads  # what its stage_seconds ran with
    return imap


def embed_scene(embedder, imap: InstanceMap, scene: Scene, segmenter: Segmenter) -> None:
    """Gives the map's instances their CLIP features (``imap.features``) and times it; nothing
    without an embedder."""
    if embedder is None:
        return
    start = time.perf_counter()
    imap.features = embedder(imap, scene, segmenter)
    imap.provenance["stage_seconds"]["embed"] = round(time.perf_counter() - start, 4)


def write_outputs(
    imap: InstanceMap,
    scene: Scene,
    rf: RunFolder,
    outputs: OutputFlags,
    label_ids: torch.Tensor | None = None,
    scores: torch.Tensor | None = None,
) -> SceneOutputs:
    """Writes a scene's benchmark files, PLY, picture and map (each atomically) into the run
    folder, as ``outputs`` asks; ``label_ids`` (K,) are the instances' benchmark class ids and
    ``scores`` (K,) what the benchmark files rank them by (None = ``imap.scores``)."""
    name = imap.scene_name
    out, bench_dir = rf.root, rf.bench_dir
    written = SceneOutputs(name)
    if outputs.export_benchmark:
        written.kinds["benchmark"] = listing = export_benchmark(
            imap,
            bench_dir,
            label_ids=label_ids,
            uniform_scores=outputs.uniform_scores,
            scores=scores,
        )
        written.masks = listed_masks(listing)
        if scene.gt is not None:  # so `ovmap-eval --pred-dir B --gt-dir B/gt` scores it
            gt_txt = bench_dir / "gt" / f"{name}.txt"
            write_ids_txt(gt_txt, scene.gt.instance_ids.numpy())
            written.kinds["gt"] = gt_txt
    if outputs.export_ply:
        written.kinds["ply"] = export_ply(imap, out / "ply" / f"{name}.ply", faces=scene.faces)
    if outputs.pictures:
        gt = scene.gt.instance_ids if scene.gt is not None else None
        normals = vertex_normals(scene.points, scene.faces) if scene.faces is not None else None
        picture = out / "pictures" / f"{name}.png"
        scores = None if outputs.uniform_scores else imap.scores  # as the AP table ranks
        save_instance_picture(
            picture,
            imap.points,
            imap.point_instance,
            gt,
            name,
            normals=normals,
            scores=scores,
            base=outputs.agnostic_base,
        )
        written.kinds["picture"] = picture
    if outputs.save_maps:
        written.kinds["map"] = imap.save(rf.map_path(name))
    return written


def eval_scene_of(
    imap: InstanceMap,
    gt_ids: torch.Tensor,
    uniform_scores: bool,
    labels: torch.Tensor | None = None,
    scores: torch.Tensor | None = None,
) -> EvalScene:
    """The evaluator's view of a map: one prediction per instance.

    ``labels`` (K,) are benchmark class ids (semantic evaluation); None = 0 for every instance,
    which the class-agnostic benchmark relabels anyway. ``scores`` (K,) rank the predictions
    (a semantic benchmark's ``SemanticPrediction.scores``); None = ``imap.scores``; either is
    replaced by 1.0 each with ``uniform_scores``.
    """
    k = imap.num_instances
    if uniform_scores:
        scores = torch.ones(k)
    elif scores is None:
        scores = imap.scores
    labels = torch.zeros(k, dtype=torch.int64) if labels is None else labels
    return EvalScene.from_instance_ids(
        imap.scene_name,
        gt_ids.numpy(),
        imap.point_instance.numpy(),
        labels=labels.numpy(),
        scores=scores.numpy(),
    )


def score_scene(
    imap: InstanceMap,
    scene: Scene,
    uniform_scores: bool,
    label_ids: torch.Tensor | None,
    scores: torch.Tensor | None = None,
) -> EvalScene | None:
    """The evaluator's view of the map against the scene's ground truth; None without it."""
    if scene.gt is None:
        return None
    return eval_scene_of(imap, scene.gt.instance_ids, uniform_scores, label_ids, scores)


class SceneDone(NamedTuple):
    """What one scene's steps leave: its map and its evaluator view (None without GT)."""

    imap: InstanceMap
    scored: EvalScene | None


def run_scene(job: Job, rf: RunFolder, name: str) -> SceneDone:
    """One scene through the job's steps."""
    scene = load_scene(job.dataset, name)
    imap = resume_scene(job, rf, name)
    fresh = imap is None
    if fresh:
        imap = map_scene(job, rf, scene)
        embed_scene(job.embedder, imap, scene, job.segmenter)
    pred = job.labeller(imap)
    label_ids, scores = (pred.label_ids, pred.scores) if pred is not None else (None, None)
    if fresh:
        written = write_outputs(imap, scene, rf, job.outputs, label_ids, scores)
        rf.record(written, job.config_key)  # written last: the scene's outputs are complete
    return SceneDone(imap, score_scene(imap, scene, job.outputs.uniform_scores, label_ids, scores))


def run_scenes(job: Job, rf: RunFolder, timings: dict[str, float]) -> Iterator[EvalScene]:
    """Runs every scene of the job in turn (``run_scene``), yielding the evaluator's view of
    each scene with ground truth as soon as it is mapped; ``timings`` gets each scene's
    seconds."""
    for i, name in enumerate(progress(job.names, desc="scenes", unit="scene"), 1):
        log.info("scene %d/%d: %s", i, len(job.names), name)
        start = time.perf_counter()
        done = run_scene(job, rf, name)
        timings[name] = round(time.perf_counter() - start, 3)
        log.info("%s: %d instances in %.1f s", name, done.imap.num_instances, timings[name])
        if done.scored is not None:
            yield done.scored
