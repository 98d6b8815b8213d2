"""Live mapping: frames in one at a time, the instance map of everything seen so far on demand.

``LiveMapper`` runs the OV-MAP pipeline's own stages (``ovmap.pipeline.OVMapPipeline``) on a
stream: each ``add(frame)`` splats the frame's synthetic depth, lifts its masks and pushes its
groups into the streaming tree merger (O(log T) nodes held, no frame kept); ``snapshot()`` merges
what the tree holds without closing it (``TreeMerger.current``), votes it into the superpoints
and post-processes it. With a prior cloud or mesh (a robot back in a mapped room) the snapshot
after the last frame is the offline map of the same frames, bit for bit: every per-frame step is
the one the offline pipeline runs, and the tree pairs the frames alike (``tests/test_live.py``).

Not yet (issue 14): a cloud that grows from the frames (no prior), CLIP features kept up to date
per snapshot and ``query``, stream sources (ROS bags), ``ovmap-live``.
"""

from __future__ import annotations

import logging
import time

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.pipeline import OVMapPipeline, instance_map
from ovmap.segment2d.base import Segmenter
from ovmap.stages.lift import groups_per_frame
from ovmap.utils.device import resolve_device

log = logging.getLogger(__name__)


class LiveMapper:
    """The OV-MAP map of a stream of frames over a prior scene cloud, queryable at any moment.

    Args:
        pipeline: the OV-MAP pipeline whose stages (depth, lift, merge, superpoints, vote,
            post-process) and device are used (``instantiate(cfg.pipeline)``).
        scene: the prior: its cloud or mesh, and its superpoints when precomputed. Its frames
            are not read (they may be empty); frames come through ``add``.
        segmenter: gives a frame's masks when ``add`` gets none (prepared once on ``scene``).

    Example::

        live = LiveMapper(instantiate(cfg.pipeline), scene, instantiate(cfg.segmenter))
        for frame in stream:
            live.add(frame)
            imap = live.snapshot()  # the map so far
    """

    def __init__(self, pipeline: OVMapPipeline, scene: Scene, segmenter: Segmenter | None = None):
        if not isinstance(pipeline, OVMapPipeline):
            raise InputError(
                f"LiveMapper runs the OV-MAP pipeline's stages (pipeline=ovmap); got "
                f"{type(pipeline).__name__}"
            )
        self.pipeline = pipeline
        self.scene = scene
        self.segmenter = segmenter
        self.device = resolve_device(pipeline.device)
        self._on_device = scene.to(self.device)
        self.points = self._on_device.points
        self.superpoints = pipeline.superpoints.run(self._on_device)  # (N,) ids 0..S-1
        pipeline.depth.prepare(self._on_device)
        if segmenter is not None:
            segmenter.prepare(scene)
        self._merger = pipeline.merge.start()
        self.num_frames = 0  # frames added, those without valid depth included
        self.skipped: list[str] = []  # frames without valid depth, left out of the tree
        self.seconds = 0.0  # time spent in add

    def add(self, frame: Frame, masks: Masks2D | None = None) -> None:
        """Adds the next frame (frames in stream order; ``frame.index`` is its stream position).

        Args:
            frame: the posed RGB-D frame.
            masks: its 2D masks at colour resolution; None = the segmenter's.

        Raises:
            InputError: no masks and no segmenter, or what the stages raise for bad input.
        """
        start = time.perf_counter()
        self.num_frames += 1
        if not bool((frame.depth > 0).any()):
            self.skipped.append(frame.name)
            if len(self.skipped) == 1:
                log.warning("%s: frame %s has no valid depth: skipped", self.scene.name, frame.name)
            return
        if masks is None:
            if self.segmenter is None:
                raise InputError("LiveMapper.add got no masks and has no segmenter")
            masks = self.segmenter(frame)
        frame, masks = frame.to(self.device), masks.to(self.device)
        depth = self.pipeline.depth(self.points, [frame])  # (1, H, W)
        lifted = self.pipeline.lift(self.points, [frame], [masks], depths=list(depth))
        for groups in groups_per_frame(lifted, num_frames=1):
            self._merger.push(groups)
        self.seconds += time.perf_counter() - start

    def snapshot(self) -> InstanceMap:
        """The ``InstanceMap`` of every frame added so far (the stream stays open).

        Raises:
            InputError: no frame with valid depth was added yet.
        """
        if self.num_frames == len(self.skipped):
            raise InputError(f"scene {self.scene.name}: no frame with valid depth was added yet")
        p = self.pipeline
        merged = p.merge.refine(self._merger.current(), self.points)
        voted = p.vote(self.superpoints.superpoint, merged, self.superpoints.num_superpoints)
        post = p.postprocess.run(self.points, voted.point_group)
        return instance_map(
            self.scene,
            post.point_instance,
            merged.best.take(post.source),
            {
                "pipeline": f"{p.name}-live",
                "num_frames": self.num_frames,
                "num_groups": merged.num_groups,
                "num_superpoints": self.superpoints.num_superpoints,
                "device": str(self.device),
            },
        )
