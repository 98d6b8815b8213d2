"""Pipelines: compose the stages over a scene's frames and return its InstanceMap.

The OV-MAP pipeline's stages hand each other one typed record each, defined beside the stage
that makes it: ``Superpoints`` (``stages/superpoints.py``) → the lift's ``LiftResult``
(``stages/lift.py``, masks scored by eq. 5) → ``MergedGroups`` with each group's best view
(``stages/merge.py``) → the voted map ``VotedGroups`` (``stages/vote.py``) →
``PostprocessResult`` (``stages/postprocess.py``) → the ``InstanceMap``, whose best views
(``scores``, ``best_view``, ``best_label``) the embed stage (``ovmap.embed.stage``) crops.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.groups import BestView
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
from ovmap.stages.score import ScoreStage
from ovmap.stages.superpoints import Superpoints, SuperpointStage
from ovmap.stages.vote import VotedGroups, VoteStage
from ovmap.utils.device import resolve_device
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


class FrameBaselinePipeline:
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

    def __init__(
        self,
        lift: LiftStage,
        batch_size: int = 8,
        min_points: int = 100,
        log_every: int = 20,
        device: str = "cpu",
    ):
        self.lift = lift
        self.batch_size = batch_size
        self.min_points = min_points
        self.log_every = log_every
        self.device = device

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""
        timer = StageTimer()
        t = time.perf_counter()
        device = resolve_device(self.device)
        points = scene.points.to(device)
        n = scene.num_points
        best_score = torch.full((n,), -1.0, device=device)
        best_mask = torch.full((n,), -1, dtype=torch.int64, device=device)
        views: list[BestView] = []  # each mask's eq. 5 record, masks numbered over all batches
        offset = 0
        batches = iter_frame_batches(scene, segmenter, self.batch_size, self.log_every, device)
        while True:
            batch = next(batches, None)
            t = timer.add("load+segment", t)
            if batch is None:
                break
            frames, masks = batch
            res = self.lift(points, frames, masks)
            t = timer.add("lift", t)
            g = res.lifted.num_masks
            entry_score = res.scores[res.lifted.mask_idx]  # (E,)
            score, arg = scatter_max(entry_score, res.lifted.point_idx, n, fill=-1.0)
            better = score > best_score
            best_score = torch.where(better, score, best_score)
            winner = offset + res.lifted.mask_idx[arg.clamp_min(0)]
            best_mask = torch.where(better, winner, best_mask)
            views.append(res.best)
            offset += g
            t = timer.add("keep best", t)
        best = BestView.cat(views).to("cpu") if views else BestView.empty()
        point_instance, kept = relabel_instances(best_mask.cpu(), offset, self.min_points)
        timer.add("keep best", t)
        return instance_map(
            scene,
            point_instance,
            best.take(kept),  # each instance is one mask: its own best view
            {
                "pipeline": self.name,
                "num_frames": len(scene.frames),
                "num_masks_3d": int(offset),
                "device": str(device),
                "stage_seconds": {k_: round(v, 4) for k_, v in timer.seconds.items()},
            },
        )


class StageTimer:
    """Accumulates wall time per stage name (seconds) for the run's provenance and benchmarks."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, name: str, start: float) -> float:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - start
        return now


class OVMapPipeline:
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
        score: each instance's confidence (``score=``: the best view's eq. 5 score by default;
            ``uniform``, the paper's; or support across views, ``ovmap.stages.score``).
        batch_size: frames lifted together.
        log_every: progress line every this many frames (0 = none); on a terminal, a bar instead.
        device: where every stage runs: ``cpu``, ``cuda``, ``cuda:<i>`` or ``auto`` (CUDA when
            available). The map comes back on the CPU either way.
    """

    name = "ovmap"

    def __init__(
        self,
        depth: DepthStage,
        lift: LiftStage,
        merge: MergeStage,
        superpoints: SuperpointStage,
        vote: VoteStage,
        postprocess: PostprocessStage,
        score: ScoreStage | None = None,
        batch_size: int = 8,
        log_every: int = 50,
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
        self.trace: PipelineTrace | None = None
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""
        timer = StageTimer()
        t = time.perf_counter()
        device = resolve_device(self.device)
        on_device = scene.to(device)  # cloud, mesh, superpoints; frames move batch by batch
        superpoints = self.superpoints.run(on_device)  # (N,) ids 0..S-1
        t = timer.add("superpoints", t)
        self.depth.prepare(on_device)
        t = timer.add("depth", t)
        merger = self.merge.start()
        points = on_device.points
        seen = self.score.start(points.shape[0])  # frames' visibility, for score=detection
        batches = iter_frame_batches(scene, segmenter, self.batch_size, self.log_every, device)
        while True:
            batch = next(batches, None)
            t = timer.add("load+segment", t)
            if batch is None:
                break
            frames, masks = batch
            depth = self.depth(points, frames)  # (B, H, W)
            t = timer.add("depth", t)
            lifted = self.lift(points, frames, masks, depths=list(depth))
            t = timer.add("lift", t)
            for groups in groups_per_frame(lifted, num_frames=len(frames)):
                merger.push(groups)
            t = timer.add("merge", t)
            if seen is not None:
                seen.observe(points, frames, depth)
                t = timer.add("score", t)
        merged = self.merge.refine(merger.finish(superpoints.superpoint), points)
        t = timer.add("merge", t)
        voted = self.vote(superpoints.superpoint, merged, superpoints.num_superpoints)
        t = timer.add("vote", t)
        post = self.postprocess.run(points, voted.point_group)
        t = timer.add("postprocess", t)
        # Each instance is a piece of one group: it inherits that group's best view and support.
        best = merged.best.take(post.source)
        scores = self.score(
            post.point_instance,
            best,
            superpoints.superpoint,
            voted.support,
            seen,
            merged.group_points(post.source),
        )
        timer.add("score", t)
        self.trace = PipelineTrace(superpoints, merged, voted, post)
        return instance_map(
            scene,
            post.point_instance,
            best._replace(score=scores.to(best.score.device)),
            {
                "pipeline": self.name,
                "num_frames": len(scene.frames),
                "num_groups": merged.num_groups,
                "num_superpoints": superpoints.num_superpoints,
                "device": str(device),
                "stage_seconds": {k_: round(v, 4) for k_, v in timer.seconds.items()},
            },
        )


class SAM3DPipeline:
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

    def __init__(
        self,
        depth: DepthStage,
        merge: SAM3DMergeStage,
        superpoints: SuperpointStage,
        batch_size: int = 8,
        log_every: int = 50,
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
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise InputError(f"pipeline.batch_size must be an int >= 1; got {batch_size!r}")
        self.depth = depth
        self.merge = merge
        self.superpoints = superpoints
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""
        timer = StageTimer()
        t = time.perf_counter()
        device = resolve_device(self.device)
        on_device = scene.to(device)
        points = on_device.points
        superpoints = self.superpoints.run(on_device) if self.merge.ensemble else None
        t = timer.add("superpoints", t)
        self.depth.prepare(on_device)
        t = timer.add("depth", t)
        merger = self.merge.start()
        batches = iter_frame_batches(scene, segmenter, self.batch_size, self.log_every, device)
        while True:
            batch = next(batches, None)
            t = timer.add("load+segment", t)
            if batch is None:
                break
            frames, masks = batch
            depth = self.depth(points, frames)  # (B, H, W)
            t = timer.add("depth", t)
            labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
            K = torch.stack([f.K for f in frames]).to(device)  # the op works in float64
            c2w = torch.stack([f.cam_to_world for f in frames]).to(device)
            clouds = self.merge.frame_clouds(depth, labels.to(device), K, c2w)
            t = timer.add("frame_clouds", t)
            for b in range(len(frames)):
                cloud = clouds.cloud(b)
                if cloud.num_points:  # the release leaves frames without points out of the tree
                    merger.push(cloud)
            t = timer.add("merge", t)
        num_clouds = merger.num_clouds
        if num_clouds == 0:
            raise InputError(f"scene {scene.name}: no frame gave SAM3D a point")
        merged = merger.finish()
        t = timer.add("merge", t)
        superpoint = superpoints.superpoint if superpoints is not None else None  # (N,)
        point_instance = self.merge.finish(merged, points, superpoint).cpu()  # (N,)
        timer.add("transfer", t)
        k = int(point_instance.max()) + 1 if point_instance.numel() else 0
        return instance_map(
            scene,
            point_instance,
            no_best_view(k),  # SAM3D has no scores and no best view
            {
                "pipeline": self.name,
                "num_frames": len(scene.frames),
                "num_frame_clouds": num_clouds,
                "num_merged_points": merged.num_points,
                "ensemble": self.merge.ensemble,
                "device": str(device),
                "stage_seconds": {k_: round(v, 4) for k_, v in timer.seconds.items()},
            },
        )


class MaskClusteringPipeline:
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

    def __init__(
        self,
        depth: DepthStage,
        merge: MaskClusteringStage,
        batch_size: int = 8,
        log_every: int = 50,
        device: str = "cpu",
    ):
        if not isinstance(merge, MaskClusteringStage):
            raise InputError(
                "pipeline=maskclustering runs MaskClustering as released and needs "
                f"merge=maskclustering; got {type(merge).__name__} "
                "(use experiment=baseline_maskclustering)"
            )
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise InputError(f"pipeline.batch_size must be an int >= 1; got {batch_size!r}")
        self.depth = depth
        self.merge = merge
        self.batch_size = batch_size
        self.log_every = log_every
        self.device = device
        self.trace: MaskClusteringResult | None = None

    def run(self, scene: Scene, segmenter: Segmenter) -> InstanceMap:
        """Builds the instance map of ``scene`` with masks from ``segmenter``."""
        timer = StageTimer()
        t = time.perf_counter()
        device = resolve_device(self.device)
        on_device = scene.to(device)
        self.depth.prepare(on_device)
        grid = self.merge.prepare(scene.points)
        t = timer.add("depth", t)
        batches = iter_frame_batches(scene, segmenter, self.batch_size, self.log_every, device)
        while True:
            batch = next(batches, None)
            t = timer.add("load+segment", t)
            if batch is None:
                break
            frames, masks = batch
            depth = self.depth(on_device.points, frames)  # (B, H, W)
            t = timer.add("depth", t)
            for b, (frame, m) in enumerate(zip(frames, masks)):
                labels = self.merge.depth_labels(m, frame)
                self.merge.add(grid, labels, depth[b], frame.K, frame.cam_to_world, frame.index)
            t = timer.add("backproject", t)
        result = self.merge.finish(scene.points)
        timer.add("cluster+postprocess", t)
        self.trace = result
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
            {
                "pipeline": self.name,
                "num_frames": len(scene.frames),
                "num_masks": result.num_masks,
                "num_undersegmented": result.num_undersegmented,
                "num_clusters": len(result.nodes),
                "num_objects": k,
                "points_in_several_objects": in_several,
                # each object's 5 masks of highest coverage (its features' views: the
                # release's find_represent_mask), as [frame index, 2D mask id, coverage]
                "representative_masks": [
                    [[int(f), int(m), round(float(c), 6)] for f, m, c in representative(masks)]
                    for masks in result.object_masks
                ],
                "device": str(device),
                "stage_seconds": {k_: round(v, 4) for k_, v in timer.seconds.items()},
            },
        )
