"""Pipelines: compose the stages over a scene's frames and return its InstanceMap.

The OV-MAP pipeline's stages hand each other one typed record each, defined beside the stage
that makes it: ``Superpoints`` (``stages/superpoints.py``) → the lift's ``LiftResult``
(``stages/lift.py``, masks scored by eq. 5) → ``MergedGroups`` with each group's best view
(``stages/merge.py``) → the voted map ``VotedGroups`` (``stages/vote.py``) →
``PostprocessResult`` (``stages/postprocess.py``) → the ``InstanceMap``, whose best views
(``scores``, ``best_view``, ``best_label``) the embed stage (``ovmap.embed.stage``) crops.

Every pipeline streams a scene the same way: ``builder = pipeline.start(scene)``, then
``builder.step(frames, masks)`` for each batch of ``iter_frame_batches``, then
``builder.finish()`` for the map (``run`` does exactly this, through ``drive``). The builder
owns the stage timer and the provenance; ``OVMapBuilder.current()`` gives the map of the frames
so far, and live mapping (``ovmap.live.mapper.LiveMapper``) composes the same builder, adding only the
grown cloud and its snapshots.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.groups import BestView, Groups
from ovmap.ops.postprocess import relabel_instances
from ovmap.ops.scatter import scatter_max
from ovmap.segment2d.base import Segmenter
from ovmap.stages.depth import DepthStage
from ovmap.stages.lift import LiftStage, groups_per_frame, labels_on_depth_grid
from ovmap.stages.maskclustering import (
    MaskClusteringResult,
    MaskClusteringStage,
    representative,
)
from ovmap.stages.merge import MergedGroups, MergeStage
from ovmap.stages.postprocess import PostprocessResult, PostprocessStage
from ovmap.stages.sam3d import SAM3DMergeStage
from ovmap.stages.score import ScoreStage, SeenFrames
from ovmap.stages.superpoints import Superpoints, SuperpointStage
from ovmap.stages.vote import VotedGroups, VoteStage
from ovmap.utils.device import resolve_device
from ovmap.utils.params import AtLeastOne, Count, checked
from ovmap.utils.progress import bar_enabled, progress
from ovmap.utils.threads import READ_AHEAD_WORKERS, read_ahead_workers

log = logging.getLogger(__name__)


def instance_map(
    scene: Scene, point_instance: Tensor, best: BestView, provenance: dict[str, object]
) -> InstanceMap:
    """The CPU ``InstanceMap`` of ``scene`` whose K instances have the best views ``best``.

    Args:
        scene: the scene mapped (its CPU points and colours go into the map).
        point_instance: (N,) int64 instance per point 0..K-1, -1 = none.
        best: K records: ``score`` → ``InstanceMap.scores`` (float32), ``frame`` →
            ``best_view``, ``label`` → ``best_label`` (int64; -1 = none).
        provenance: the map's provenance.
    """
    return InstanceMap(
        scene_name=scene.name,
        points=scene.points,
        colors=scene.colors,
        point_instance=point_instance.cpu(),
        scores=best.score.to(torch.float32).cpu(),
        best_view=best.frame.long().cpu(),
        best_label=best.label.long().cpu(),
        provenance=provenance,
    )


def no_best_view(k: int) -> BestView:
    """K records of a baseline without scores or best views: score 1.0, frame and label -1."""
    return BestView(
        torch.ones(k, dtype=torch.float32),
        torch.full((k,), -1, dtype=torch.int64),
        torch.full((k,), -1, dtype=torch.int64),
    )


@dataclass
class PipelineTrace:
    """The records the last ``OVMapPipeline.run`` handed between its stages (for analysis:
    ``experiments/breakdown.py`` tells merge errors from voting and post-processing ones)."""

    superpoints: Superpoints
    merged: MergedGroups
    voted: VotedGroups
    post: PostprocessResult


def iter_frame_batches(
    scene: Scene,
    segmenter: Segmenter,
    batch_size: int,
    log_every: int = 0,
    device: torch.device | None = None,
    workers: int | None = None,
) -> Iterator[tuple[list[Frame], list[Masks2D]]]:
    """Yields (frames, masks) in batches of ``batch_size``, reading frames lazily.

    Each frame is segmented where its source loaded it (the CPU; a segmenter with a model puts
    it on its own device), then frame and masks move to ``device`` (None = left where they are).
    Frames without any valid depth are skipped with one warning that counts them at the end.
    On a terminal (stderr a TTY) a bar over the frames replaces the ``log_every`` lines.

    When the frame source's ``load`` is thread-safe (``FrameSource.threadsafe_load``: files
    decoded), ``workers`` threads (None = what the thread policy gives,
    ``ovmap.utils.threads.read_ahead_workers``; ``READ_AHEAD_WORKERS`` without one) read up to
    two batches ahead while the caller computes the current one, and segment them too when the
    segmenter is (``Segmenter.threadsafe``: precomputed or cached masks); a model segments in
    the calling thread. Frames come out in order and an error comes out at the frame that
    raised it, as without threads.
    """
    n = len(scene.frames)
    if n == 0:
        raise InputError(f"scene {scene.name} has no frames")
    segmenter.prepare(scene)
    workers = read_ahead_workers(READ_AHEAD_WORKERS) if workers is None else int(workers)
    threaded = workers > 0 and scene.frames.threadsafe_load
    segment_ahead = threaded and segmenter.threadsafe

    def read(i: int) -> tuple[Frame, bool, Masks2D | None]:
        frame = scene.frames[i]
        depth = frame.depth
        # numpy on the CPU: torch ops here would start intra-op threads in every reader thread
        valid = bool((depth.numpy() > 0).any() if depth.device.type == "cpu" else (depth > 0).any())
        if not valid or not segment_ahead:
            return frame, valid, None
        masks = segmenter(frame)
        if masks.labels.device.type == "cpu":
            labels_on_depth_grid(masks, frame)  # kept on the masks for the lift
        return frame, valid, masks

    skipped: list[str] = []
    frames: list[Frame] = []
    masks: list[Masks2D] = []
    start = time.perf_counter()
    bar = bar_enabled()  # a bar on a terminal, else the log_every lines
    pool = ThreadPoolExecutor(workers, thread_name_prefix="ovmap-read") if threaded else None
    ahead: deque[Future] = deque()
    submitted = 0
    try:
        for i in progress(range(n), desc=scene.name, unit="frame", enabled=bar, leave=False):
            if pool is None:
                frame, valid, m = read(i)
            else:
                while submitted < n and submitted < i + 2 * batch_size:
                    ahead.append(pool.submit(read, submitted))
                    submitted += 1
                frame, valid, m = ahead.popleft().result()
            if not valid:
                skipped.append(frame.name)
            else:
                m = segmenter(frame) if m is None else m
                frames.append(frame if device is None else frame.to(device))
                masks.append(m if device is None else m.to(device))
            if len(frames) == batch_size or (i == n - 1 and frames):
                yield frames, masks
                frames, masks = [], []
            if log_every and not bar and ((i + 1) % log_every == 0 or i == n - 1):
                log.info(
                    "%s: %d/%d frames (%.1f s)", scene.name, i + 1, n, time.perf_counter() - start
                )
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    if skipped:
        log.warning(
            "%s: skipped %d frame(s) with no valid depth: %s",
            scene.name,
            len(skipped),
            ", ".join(skipped[:10]) + (" ..." if len(skipped) > 10 else ""),
        )
    if len(skipped) == n:
        raise InputError(f"scene {scene.name}: none of its {n} frames has valid depth")


class StageTimer:
    """Accumulates wall time per stage name (seconds) for the run's provenance and benchmarks."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, name: str, start: float) -> float:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - start
        return now


class SceneBuilder(Protocol):
    """One scene's map, built batch by batch (``StreamingPipeline.start``)."""

    device: torch.device

    def lap(self, stage: str) -> None:
        """Charges the time since the last lap to ``stage``."""

    def step(self, frames: list[Frame], masks: list[Masks2D]) -> None:
        """Adds the next batch of frames (in order, on ``device``) and their masks."""

    def finish(self) -> InstanceMap:
        """The scene's map (CPU), from every batch stepped."""


@runtime_checkable
class Pipeline(Protocol):
    """What the main job needs of a pipeline (``ovmap.job.Job``).

    Attributes:
        device: where it computes (``cpu``, ``cuda``, ``cuda:<i>`` or ``auto``).
        score_method: the ``score.method`` its instances' confidences follow; None for a
            pipeline without a score stage (the baselines keep their own).
    """

    device: str
    score_method: str | None

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""


def drive(
    builder: SceneBuilder, batches: Iterable[tuple[list[Frame], list[Masks2D]]]
) -> InstanceMap:
    """Feeds every batch to ``builder`` (reading them is timed as ``load+segment``) and returns
    its map: the one frame loop every pipeline runs."""
    batches = iter(batches)
    while True:
        batch = next(batches, None)
        builder.lap("load+segment")
        if batch is None:
            break
        builder.step(*batch)
    return builder.finish()


class BuilderBase:
    """A builder's timer, device and provenance (each pipeline's builder extends it).

    Args:
        name: the pipeline's name (the provenance's ``pipeline``).
        scene: the scene mapped (its frames count in the provenance).
        device: where the pipeline runs (``resolve_device``'s argument).
    """

    def __init__(self, name: str, scene: Scene | None, device: str | torch.device):
        self.timer = StageTimer()
        self._t = time.perf_counter()
        self.name = name
        self.scene = scene
        self.device = resolve_device(device)

    def lap(self, stage: str) -> None:
        """Charges the time since the last lap to ``stage``."""
        self._t = self.timer.add(stage, self._t)

    def provenance(self, **counts: object) -> dict[str, object]:
        """The map's provenance: the pipeline, the frames, ``counts``, the device and each
        stage's seconds so far."""
        return {
            "pipeline": self.name,
            "num_frames": len(self.scene.frames),
            **counts,
            "device": str(self.device),
            "stage_seconds": {k: round(v, 4) for k, v in self.timer.seconds.items()},
        }


class StreamingPipeline:
    """A pipeline whose ``run`` drives its builder over the scene's frame batches.

    Subclasses set ``name``, ``batch_size``, ``log_every`` and ``device`` and define ``start``.
    """

    name = "pipeline"
    batch_size = 8
    log_every = 50
    device = "cpu"
    score_method: str | None = None

    def start(self, scene: Scene) -> SceneBuilder:
        """The builder of ``scene``'s map."""
        raise NotImplementedError

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""
        builder = self.start(scene)
        batches = iter_frame_batches(
            scene, segmenter, self.batch_size, self.log_every, builder.device
        )
        return drive(builder, batches)


class FrameBaselinePipeline(StreamingPipeline):
    """The trivial baseline: every frame's masks lifted without merging.

    Each point keeps the highest-scoring 3D mask that covers it over all frames; each surviving
    mask becomes an instance. It is the floor the OV-MAP pipeline (merge + superpoint voting)
    must beat, and exercises loading, segmentation, lifting, the map and the evaluator for real.

    Args:
        lift: the lift stage.
        batch_size: frames lifted together.
        min_points: instances with fewer points are dropped.
        log_every: progress line every this many frames (0 = none); on a terminal, a bar instead.
        device: where the lift runs: ``cpu``, ``cuda``, ``cuda:<i>`` or ``auto``.
    """

    name = "frame_baseline"

    @checked("pipeline")
    def __init__(
        self,
        lift: LiftStage,
        batch_size: AtLeastOne = 8,
        min_points: Count = 100,
        log_every: Count = 20,
        device: str = "cpu",
    ):
        self.lift = lift
        self.batch_size = batch_size
        self.min_points = min_points
        self.log_every = log_every
        self.device = device

    def start(self, scene: Scene) -> FrameBaselineBuilder:
        """The builder of ``scene``'s map."""
        return FrameBaselineBuilder(self, scene)


class FrameBaselineBuilder(BuilderBase):
    """``FrameBaselinePipeline``'s map of one scene: the best-scoring mask of each point so far."""

    def __init__(self, pipeline: FrameBaselinePipeline, scene: Scene):
        super().__init__(pipeline.name, scene, pipeline.device)
        self.pipeline = pipeline
        self.points = scene.points.to(self.device)
        n = scene.num_points
        self.best_score = torch.full((n,), -1.0, device=self.device)
        self.best_mask = torch.full((n,), -1, dtype=torch.int64, device=self.device)
        self.views: list[BestView] = []  # each mask's eq. 5 record, numbered over all batches
        self.num_masks = 0

    def step(self, frames: list[Frame], masks: list[Masks2D]) -> None:
        res = self.pipeline.lift(self.points, frames, masks)
        self.lap("lift")
        entry_score = res.scores[res.lifted.mask_idx]  # (E,)
        n = self.points.shape[0]
        score, arg = scatter_max(entry_score, res.lifted.point_idx, n, fill=-1.0)
        better = score > self.best_score
        self.best_score = torch.where(better, score, self.best_score)
        winner = self.num_masks + res.lifted.mask_idx[arg.clamp_min(0)]
        self.best_mask = torch.where(better, winner, self.best_mask)
        self.views.append(res.best)
        self.num_masks += res.lifted.num_masks
        self.lap("keep best")

    def finish(self) -> InstanceMap:
        best = BestView.cat(self.views).to("cpu") if self.views else BestView.empty()
        point_instance, kept = relabel_instances(
            self.best_mask.cpu(), self.num_masks, self.pipeline.min_points
        )
        self.lap("keep best")
        return instance_map(
            self.scene,
            point_instance,
            best.take(kept),  # each instance is one mask: its own best view
            self.provenance(num_masks_3d=int(self.num_masks)),
        )


class OVMapPipeline(StreamingPipeline):
    """OV-MAP (paper Sec. III): depth → lift → pairwise tree merge → superpoint voting → cleanup.

    Frames stream through in batches; the merge tree holds O(log T) partial nodes, so no stage
    keeps all frames (or all frames' masks) in memory.

    Args:
        depth: which depth the lift uses (raw / synthetic / supplemented, paper eq. 1).
        lift: 2D masks → 3D masks on P, scored α·pixels + β·points (eq. 5).
        merge: the OR-rule tree merge (OR eq. 2, merge rule eq. 3), another ratio
            (``min_ratio``, ``iou``), or none (not SAM3D's own released merge, ``merge=sam3d``:
            that runs in ``SAM3DPipeline``).
        superpoints: segments voted on (Felzenszwalb on the mesh or on the cloud, precomputed,
            none).
        vote: dominant-group voting inside each superpoint (eq. 4).
        postprocess: DBSCAN split, small-instance removal, optional kNN smoothing.
        score: each instance's confidence (``score.method``: the best view's eq. 5 score by default;
            ``uniform``, the paper's; or support across views, ``ovmap.stages.score``). Its
            visibility test's depth tolerance follows the projection lift's unless set.
        batch_size: frames lifted together.
        log_every: progress line every this many frames (0 = none); on a terminal, a bar instead.
        device: where every stage runs: ``cpu``, ``cuda``, ``cuda:<i>`` or ``auto`` (CUDA when
            available). The map comes back on the CPU either way.
    """

    name = "ovmap"

    @checked("pipeline")
    def __init__(
        self,
        depth: DepthStage,
        lift: LiftStage,
        merge: MergeStage,
        superpoints: SuperpointStage,
        vote: VoteStage,
        postprocess: PostprocessStage,
        score: ScoreStage | None = None,
        batch_size: AtLeastOne = 8,
        log_every: Count = 50,
        device: str = "cpu",
    ):
        if isinstance(merge, SAM3DMergeStage):
            raise InputError(
                "merge=sam3d is SAM3D's released merge (its own frame clouds, tree and transfer "
                "to the scene) and runs only in its own pipeline: use pipeline=sam3d, or "
                "experiment=baseline_sam3d for SAM3D as released. OV-MAP's tree with SAM3D's "
                "min-ratio overlap is merge.rule=min_ratio."
            )
        if isinstance(merge, MaskClusteringStage):
            raise InputError(
                "merge=maskclustering is MaskClustering's whole released method (its own "
                "back-projection, clustering and post-processing) and runs only in its own "
                "pipeline: use pipeline=maskclustering, or experiment=baseline_maskclustering. "
                "Its view-consensus clustering inside OV-MAP is merge=consensus."
            )
        self.depth = depth
        self.lift = lift
        self.merge = merge
        self.superpoints = superpoints
        self.vote = vote
        self.postprocess = postprocess
        self.score = score if score is not None else ScoreStage()
        if self.score.follows_lift and isinstance(lift, LiftStage):
            # one tolerance: a frame sees a point for the score as the projection lift attaches it
            self.score.depth_tolerance = float(lift.depth_tolerance)
        self.trace: PipelineTrace | None = None
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device

    @property
    def score_method(self) -> str:
        """The score stage's ``score.method`` (``Pipeline.score_method``)."""
        return self.score.method

    def start(self, scene: Scene | None) -> OVMapBuilder:
        """The builder of ``scene``'s map (None = a scene that grows with the frames: live
        mapping without a prior, which passes the points to each ``step``)."""
        return OVMapBuilder(self, scene)


class OVMapBuilder(BuilderBase):
    """``OVMapPipeline``'s map of one scene, batch by batch: the lift of each batch pushed into
    the merge tree; ``current()`` / ``finish()`` run the tail (refine → vote → post-process →
    score) on the tree's groups so far.

    Args:
        pipeline: the stages.
        scene: the scene; its superpoints are computed and its depth prepared here. None = no
            scene yet (live mapping without a prior): ``step`` then takes the points the masks
            are lifted onto, and the map is made by ``assemble`` on the caller's scene.
    """

    def __init__(self, pipeline: OVMapPipeline, scene: Scene | None):
        super().__init__(pipeline.name, scene, pipeline.device)
        self.pipeline = pipeline
        self.on_device: Scene | None = None
        self.superpoints: Superpoints | None = None
        self.seen: SeenFrames | None = None
        if scene is not None:
            self.on_device = scene.to(self.device)  # cloud, mesh, superpoints; not the frames
            self.superpoints = pipeline.superpoints.run(self.on_device)  # (N,) ids 0..S-1
            self.lap("superpoints")
            pipeline.depth.prepare(self.on_device)
            self.lap("depth")
        self.merger = pipeline.merge.start()
        if scene is not None:
            # frames' visibility, for score.method=detection
            self.seen = pipeline.score.start(self.on_device.points.shape[0])

    def step(self, frames: list[Frame], masks: list[Masks2D], points: Tensor | None = None) -> None:
        """Lifts the batch onto the scene's points (or ``points``, the cloud grown so far) and
        pushes each frame's groups into the tree."""
        p = self.pipeline
        if points is None:
            if self.on_device is None:
                raise InputError("OVMapBuilder.step without a scene needs the points")
            points = self.on_device.points
        depth = p.depth(points, frames)  # (B, H, W)
        self.lap("depth")
        lifted = p.lift(points, frames, masks, depths=list(depth))
        self.lap("lift")
        for groups in groups_per_frame(lifted, num_frames=len(frames)):
            self.merger.push(groups)
        self.lap("merge")
        if self.seen is not None:
            self.seen.observe(points, frames, depth)
            self.lap("score")

    def assemble(
        self, points: Tensor, superpoints: Superpoints, groups: Groups
    ) -> tuple[PipelineTrace, BestView]:
        """The tail on the tree's ``groups`` over ``points`` and their ``superpoints``: the
        records and the instances' best views with their confidences."""
        p = self.pipeline
        merged = p.merge.refine(groups, points)
        self.lap("merge")
        voted = p.vote(superpoints.superpoint, merged, superpoints.num_superpoints)
        self.lap("vote")
        post = p.postprocess.run(points, voted.point_group)
        self.lap("postprocess")
        # Each instance is a piece of one group: it inherits that group's best view and support.
        best = merged.best.take(post.source)
        scores = p.score(
            post.point_instance,
            best,
            superpoints.superpoint,
            voted.support,
            self.seen,
            merged.group_points(post.source),
        )
        self.lap("score")
        trace = PipelineTrace(superpoints, merged, voted, post)
        return trace, best._replace(score=scores.to(best.score.device))

    def _scene_superpoints(self) -> Superpoints:
        if self.on_device is None or self.superpoints is None:
            raise InputError(
                "OVMapBuilder without a scene has no map of its own; live mapping makes its "
                "maps with assemble on the grown cloud or mesh"
            )
        return self.superpoints

    def _map(self, groups: Groups) -> InstanceMap:
        assert self.on_device is not None and self.superpoints is not None
        trace, best = self.assemble(self.on_device.points, self.superpoints, groups)
        self.pipeline.trace = trace
        return instance_map(
            self.scene,
            trace.post.point_instance,
            best,
            self.provenance(
                num_groups=trace.merged.num_groups,
                num_superpoints=self.superpoints.num_superpoints,
            ),
        )

    def current(self) -> InstanceMap:
        """The map of the frames stepped so far (the stream stays open)."""
        superpoints = self._scene_superpoints()
        return self._map(self.merger.current(superpoints.superpoint))

    def finish(self) -> InstanceMap:
        """The scene's map; the tree is reset."""
        superpoints = self._scene_superpoints()
        return self._map(self.merger.finish(superpoints.superpoint))


class SAM3DPipeline(StreamingPipeline):
    """SAM3D as released (Pointcept/SegmentAnything3D): frame clouds → pairwise tree → scene.

    Each frame's depth (``depth=raw`` for SAM3D as released) and its masks on the depth grid
    (``labels_on_depth_grid``) become a voxelized labelled cloud; the clouds stream into the
    merge's binary-counter tree, which holds O(log T) merged nodes — each no larger than the
    scene at the merge voxel — rather than all T frame clouds, so memory stays bounded by the
    scene, not the sequence. The merged cloud's labels are carried to the scene points, and
    optionally fused with superpoints (``merge.ensemble``). Every instance scores 1.0 (SAM3D
    has no scores) and has no best view (-1).

    Args:
        depth: which depth the frame clouds use (SAM3D: ``raw``).
        merge: SAM3D's merge (``merge=sam3d``, a ``SAM3DMergeStage``).
        superpoints: superpoints of the ensemble (computed only when ``merge.ensemble``).
        batch_size: frames unprojected and voxelized together.
        log_every: progress line every this many frames (0 = none); on a terminal, a bar instead.
        device: where it runs: ``cpu``, ``cuda``, ``cuda:<i>`` or ``auto``; nearest-neighbour
            searches run on the CPU either way (``ovmap.ops.sam3d.nearest_neighbors``). The
            map comes back on the CPU.
    """

    name = "sam3d"

    @checked("pipeline")
    def __init__(
        self,
        depth: DepthStage,
        merge: SAM3DMergeStage,
        superpoints: SuperpointStage,
        batch_size: AtLeastOne = 8,
        log_every: Count = 50,
        device: str = "cpu",
    ):
        if not isinstance(merge, SAM3DMergeStage):
            raise InputError(
                "pipeline=sam3d runs SAM3D's released merge and needs merge=sam3d; got "
                f"{type(merge).__name__} (use experiment=baseline_sam3d)"
            )
        if merge.ensemble and getattr(superpoints, "method", None) == "none":
            raise InputError(
                "merge.ensemble=true fuses SAM3D's labels with superpoints, but superpoints=none "
                "makes every point its own; use superpoints=felzenszwalb or precomputed "
                "(experiment=baseline_sam3d_ensemble)"
            )
        self.depth = depth
        self.merge = merge
        self.superpoints = superpoints
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device

    def start(self, scene: Scene) -> SAM3DBuilder:
        """The builder of ``scene``'s map."""
        return SAM3DBuilder(self, scene)


class SAM3DBuilder(BuilderBase):
    """``SAM3DPipeline``'s map of one scene: each batch's frame clouds pushed into its tree."""

    def __init__(self, pipeline: SAM3DPipeline, scene: Scene):
        super().__init__(pipeline.name, scene, pipeline.device)
        self.pipeline = pipeline
        on_device = scene.to(self.device)
        self.points = on_device.points
        ensemble = pipeline.merge.ensemble
        self.superpoints = pipeline.superpoints.run(on_device) if ensemble else None
        self.lap("superpoints")
        pipeline.depth.prepare(on_device)
        self.lap("depth")
        self.merger = pipeline.merge.start()

    def step(self, frames: list[Frame], masks: list[Masks2D]) -> None:
        p, device = self.pipeline, self.device
        depth = p.depth(self.points, frames)  # (B, H, W)
        self.lap("depth")
        labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
        K = torch.stack([f.K for f in frames]).to(device)  # the op works in float64
        c2w = torch.stack([f.cam_to_world for f in frames]).to(device)
        clouds = p.merge.frame_clouds(depth, labels.to(device), K, c2w)
        self.lap("frame_clouds")
        for b in range(len(frames)):
            cloud = clouds.cloud(b)
            if cloud.num_points:  # the release leaves frames without points out of the tree
                self.merger.push(cloud)
        self.lap("merge")

    def finish(self) -> InstanceMap:
        num_clouds = self.merger.num_clouds
        if num_clouds == 0:
            raise InputError(f"scene {self.scene.name}: no frame gave SAM3D a point")
        merged = self.merger.finish()
        self.lap("merge")
        sp = self.superpoints.superpoint if self.superpoints is not None else None  # (N,)
        point_instance = self.pipeline.merge.finish(merged, self.points, sp).cpu()  # (N,)
        self.lap("transfer")
        k = int(point_instance.max()) + 1 if point_instance.numel() else 0
        return instance_map(
            self.scene,
            point_instance,
            no_best_view(k),  # SAM3D has no scores and no best view
            self.provenance(
                num_frame_clouds=num_clouds,
                num_merged_points=merged.num_points,
                ensemble=self.pipeline.merge.ensemble,
            ),
        )


class MaskClusteringPipeline(StreamingPipeline):
    """MaskClustering as released (``PKU-EPIC/MaskClustering``, CVPR 2024): every frame's 2D
    masks back-projected with the depth and claimed on the scene points by its ball query,
    clustered by view consensus over all frames at once, split, point-filtered and cleaned
    (``MaskClusteringStage``, ``ovmap.ops.maskclustering``).

    Its objects may overlap (a point claimed by two objects' masks); the ``InstanceMap`` gives
    a point in several to the smallest of them (the earliest on a tie), and ``trace`` keeps the
    objects as they are (``MaskClusteringResult``), which is what the release writes and scores.
    Every object scores 1.0 and has no best view (-1): its features come from its own
    representative masks (``embed=clip embed.views=masks``).

    Args:
        depth: which depth the masks are back-projected with (the release: ``raw``; its
            ScanNet++ runs use depth rendered from the mesh: ``depth=synthetic``).
        merge: ``merge=maskclustering`` (a ``MaskClusteringStage``).
        batch_size: frames read together.
        log_every: progress line every this many frames (0 = none).
        device: where the depth stage runs; the rest runs on the CPU.
    """

    name = "maskclustering"

    @checked("pipeline")
    def __init__(
        self,
        depth: DepthStage,
        merge: MaskClusteringStage,
        batch_size: AtLeastOne = 8,
        log_every: Count = 50,
        device: str = "cpu",
    ):
        if not isinstance(merge, MaskClusteringStage):
            raise InputError(
                "pipeline=maskclustering runs MaskClustering as released and needs "
                f"merge=maskclustering; got {type(merge).__name__} "
                "(use experiment=baseline_maskclustering)"
            )
        self.depth = depth
        self.merge = merge
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device
        self.trace: MaskClusteringResult | None = None

    def start(self, scene: Scene) -> MaskClusteringBuilder:
        """The builder of ``scene``'s map."""
        return MaskClusteringBuilder(self, scene)


class MaskClusteringBuilder(BuilderBase):
    """``MaskClusteringPipeline``'s map of one scene: every frame's masks back-projected as it
    comes, clustered over all of them at ``finish``."""

    def __init__(self, pipeline: MaskClusteringPipeline, scene: Scene):
        super().__init__(pipeline.name, scene, pipeline.device)
        self.pipeline = pipeline
        self.on_device = scene.to(self.device)
        pipeline.depth.prepare(self.on_device)
        self.grid = pipeline.merge.prepare(scene.points)
        self.lap("depth")

    def step(self, frames: list[Frame], masks: list[Masks2D]) -> None:
        merge = self.pipeline.merge
        depth = self.pipeline.depth(self.on_device.points, frames)  # (B, H, W)
        self.lap("depth")
        for b, (frame, m) in enumerate(zip(frames, masks)):
            labels = merge.depth_labels(m, frame)
            merge.add(self.grid, labels, depth[b], frame.K, frame.cam_to_world, frame.index)
        self.lap("backproject")

    def finish(self) -> InstanceMap:
        scene = self.scene
        result = self.pipeline.merge.finish(scene.points)
        self.lap("cluster+postprocess")
        self.pipeline.trace = result
        n = scene.num_points
        k = len(result.objects)
        point_instance = torch.full((n,), -1, dtype=torch.int64)
        size = torch.tensor([o.shape[0] for o in result.objects], dtype=torch.int64)
        # the smallest object holding a point takes it (the earliest of equal sizes)
        for i in sorted(range(k), key=lambda i: (-int(size[i]), -i)):
            point_instance[torch.from_numpy(result.objects[i])] = i
        in_several = 0
        if k:
            counts = torch.bincount(torch.from_numpy(np.concatenate(result.objects)), minlength=n)
            in_several = int((counts > 1).sum())
        return instance_map(
            scene,
            point_instance,
            no_best_view(k),
            self.provenance(
                num_masks=result.num_masks,
                num_undersegmented=result.num_undersegmented,
                num_clusters=len(result.nodes),
                num_objects=k,
                points_in_several_objects=in_several,
                # each object's 5 masks of highest coverage (its features' views: the
                # release's find_represent_mask), as [frame index, 2D mask id, coverage]
                representative_masks=[
                    [[int(f), int(m), round(float(c), 6)] for f, m, c in representative(masks)]
                    for masks in result.object_masks
                ],
            ),
        )
