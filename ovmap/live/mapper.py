"""Live mapping: frames in one at a time, the instance map of everything seen so far on demand.

``LiveMapper`` composes the OV-MAP pipeline's own scene builder (``ovmap.pipeline.OVMapBuilder``,
what ``OVMapPipeline.run`` drives): each ``add(frame)`` is the builder's ``step`` on one frame
(the frame's synthetic depth, the lift of its masks, its groups pushed into the streaming tree,
O(log T) nodes held); ``snapshot()`` merges what the tree holds without closing it
(``TreeMerger.current``) and runs the builder's tail (``OVMapBuilder.assemble``: vote into the
superpoints, post-process, score) and, with an embed stage, gives CLIP features to the instances whose best view
is new; ``query(texts)`` answers on the latest snapshot.

Two scene modes:

- **prior** (``scene`` given: a robot back in a mapped room): the frames are lifted onto the
  scene's cloud or mesh. The snapshot after the last frame is the offline map of the same frames,
  bit for bit: every per-frame step is the one the offline pipeline runs, and the tree pairs the
  frames alike (``tests/test_live.py``).
- **no prior** (``scene=None``): the cloud grows from the frames (``ovmap.ops.voxelmap``: one
  point per voxel of unprojected depth, ids stable as it grows); each frame's synthetic depth is
  rendered from the cloud as it stands (the frame's own depth integrated first) and its masks
  are lifted onto it. With a **grown mesh** (``mesh``, ``ovmap.ops.tsdf.TSDFMesh``: a TSDF
  fused frame by frame beside the cloud, ``experiment=live_no_prior``) each snapshot extracts
  the mesh, segments it with the offline Segmentator (``superpoints=felzenszwalb``), carries
  the groups from the cloud to its vertices (each vertex joins the groups of its nearest cloud
  point, ``ovmap.ops.groups.carry_groups``) and makes the map on the mesh, as the offline
  pipeline does on a scan's; without one the map lives on the cloud, with superpoints of its
  kNN graph (``superpoints=felzenszwalb_cloud``).

Bounded memory: no frame is kept unless an embed stage needs it, and then only frames that are
the best view of some group the tree holds (``TreeMerger.best_frames``); the CLIP features of
(frame, mask) best views are kept while some held group still has that best view.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.data.types import Frame, ListFrameSource, Masks2D, Scene
from ovmap.embed.stage import EmbedStage
from ovmap.embed.views import best_view_crops
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.groups import carry_groups
from ovmap.ops.lift import depth_visible
from ovmap.ops.nearest_numba import nearest_within
from ovmap.ops.scatter import scatter_sum
from ovmap.ops.tsdf import TSDFMesh
from ovmap.ops.voxelmap import VoxelCloud
from ovmap.pipeline import OVMapPipeline, instance_map
from ovmap.query import QueryHit, TextEncoder, query_map
from ovmap.segment2d.base import Segmenter
from ovmap.utils.device import resolve_device
from ovmap.utils.params import Metres, checked

log = logging.getLogger(__name__)

CLOUD_SUPERPOINTS = ("felzenszwalb_cloud", "none")
"""Superpoint methods that work on a cloud grown from the frames (no mesh, no segs.json)."""


class _Kept(NamedTuple):
    """A frame kept for its crops (CPU; colour still lazy when its loader made it so)."""

    frame: Frame
    masks: Masks2D


class _KeptFrames(Sequence):
    """The kept frames as the frame sequence ``best_view_crops`` indexes by frame index."""

    def __init__(self, kept: dict[int, _Kept]):
        self.kept = kept

    def __len__(self) -> int:
        return max(self.kept, default=-1) + 1

    def __getitem__(self, f):  # type: ignore[override]
        if f not in self.kept:
            raise InputError(f"live map: frame {f} is a best view but was not kept (a bug)")
        return self.kept[f].frame


class LiveMapper:
    """The OV-MAP map of a stream of frames, with or without a prior cloud, queryable any time.

    Args:
        pipeline: the OV-MAP pipeline whose stages (depth, lift, merge, superpoints, vote,
            post-process) and device are used (``instantiate(cfg.pipeline)``).
        scene: the prior: its cloud or mesh, and its superpoints when precomputed; its frames
            are not read (they may be empty); frames come through ``add``. None = no prior: the
            cloud grows from the frames (``cloud``), and the superpoints must work on a bare
            cloud (``CLOUD_SUPERPOINTS``).
        segmenter: gives a frame's masks when ``add`` gets none. With a prior it is prepared on
            ``scene`` here; without one the caller prepares it (a simulated segmenter needs the
            true scene).
        embed: the embed stage (``instantiate(cfg.embed)``, ``views=best``) that gives each
            snapshot's instances CLIP features; None = maps without features.
        cloud: the growing cloud of the no-prior mode; None = ``VoxelCloud()`` (3 cm voxels) on
            the pipeline's device. Ignored with a prior.
        name: the map's scene name without a prior (``scene.name`` with one).
        mesh: no prior only: a TSDF fused with the frames (``TSDFMesh``); each snapshot is then
            made on its extracted mesh (any superpoint method but ``precomputed``; the paper's
            ``felzenszwalb`` reads its faces). None = the map lives on the grown cloud.
        mesh_carry: metres; a mesh vertex farther than this from every cloud point joins no
            group (its superpoint's vote may still give it one). None = 1.5 cloud voxels.

    Example::

        live = LiveMapper(instantiate(cfg.pipeline), None, segmenter, embed,
                          cloud=VoxelCloud(), mesh=TSDFMesh())  # ovmap.live.cli.live_mapper(cfg)
        for frame in stream:
            live.add(frame)
            if frame.index % 50 == 0:
                live.snapshot()
                print(live.query(["a water purifier"])[0][:1])
    """

    @checked("live")
    def __init__(
        self,
        pipeline: OVMapPipeline,
        scene: Scene | None = None,
        segmenter: Segmenter | None = None,
        embed: EmbedStage | None = None,
        cloud: VoxelCloud | None = None,
        name: str = "live",
        mesh: TSDFMesh | None = None,
        mesh_carry: Metres | None = None,
    ):
        if not isinstance(pipeline, OVMapPipeline):
            raise InputError(
                f"LiveMapper runs the OV-MAP pipeline's stages (pipeline=ovmap); got "
                f"{type(pipeline).__name__}"
            )
        if embed is not None and embed.views != "best":
            raise InputError(
                f"live maps take each instance's crop from its best view (embed.views=best); "
                f"embed.views={embed.views!r} needs every frame after the last one"
            )
        if pipeline.score.needs_frames:
            raise InputError(
                f"score.method={pipeline.score.method} counts the frames that see each instance, which a "
                "live map does not keep; use score.method=views, support, agreement, confidence, eq5 or "
                "uniform"
            )
        self.pipeline = pipeline
        self.scene = scene
        self.segmenter = segmenter
        self.embed = embed
        self.device = resolve_device(pipeline.device)
        self.cloud: VoxelCloud | None = None
        self.mesh: TSDFMesh | None = None
        if scene is None:
            method = pipeline.superpoints.method
            if mesh is None and method not in CLOUD_SUPERPOINTS:
                raise InputError(
                    f"live mapping without a prior and without a grown mesh (live.mesh) has a "
                    f"bare cloud, so superpoints={method} cannot run on it; use "
                    f"superpoints={' or '.join(CLOUD_SUPERPOINTS)}, or grow a mesh "
                    "(experiment=live_no_prior sets live.mesh)"
                )
            if mesh is not None and method == "precomputed":
                raise InputError(
                    "live mapping without a prior has no segs.json for its grown mesh; use "
                    "superpoints=felzenszwalb (the paper's, on the mesh), felzenszwalb_cloud or none"
                )
            self.cloud = cloud if cloud is not None else VoxelCloud(device=self.device)
            self.mesh = mesh
            self.mesh_carry = 1.5 * self.cloud.voxel if mesh_carry is None else float(mesh_carry)
            self.name = name
        # the offline pipeline's builder: with a prior it computes the superpoints and prepares
        # the depth on the scene; without one the cloud's points go to each step
        self._builder = pipeline.start(scene)
        self._merger = self._builder.merger
        if scene is not None:
            if segmenter is not None:
                segmenter.prepare(scene)
            self.name = scene.name
        self._kept: dict[int, _Kept] = {}  # frames that are a held group's best view (embed)
        self._features: dict[tuple[int, int], Tensor] = {}  # (frame, label) → (C,) feature
        self._last_index: int | None = None
        self.latest: InstanceMap | None = None  # the last snapshot
        self.num_frames = 0  # frames added, those skipped included
        self.skipped: list[str] = []  # frames without valid depth or pose, left out of the tree
        self.seconds = 0.0  # time spent in add
        self.embedded = 0  # instances whose feature was computed (not taken from the cache)

    @property
    def points(self) -> Tensor:
        """(N, 3) the cloud the masks are lifted onto: the prior's, or the grown one so far."""
        if self.cloud is not None:
            return self.cloud.points
        assert self._builder.on_device is not None
        return self._builder.on_device.points

    def nbytes(self) -> dict[str, int]:
        """Bytes held now: the merge tree's nodes, the grown cloud, the kept frames (their
        decoded tensors; colour still on disk counts nothing) and the cached features."""

        def size(t: Tensor | None) -> int:
            return 0 if t is None else t.element_size() * t.numel()

        frames = 0
        for kept in self._kept.values():
            f = kept.frame
            colour = 0 if f.color_is_lazy else size(f.rgb)
            frames += colour + size(f.depth) + size(kept.masks.labels)
        return {
            "merge": self._merger.nbytes(),
            "cloud": 0 if self.cloud is None else self.cloud.nbytes(),
            "mesh": 0 if self.mesh is None else self.mesh.nbytes(),
            "kept_frames": frames,
            "features": sum(size(t) for t in self._features.values()),
        }

    @property
    def kept_frames(self) -> int:
        """Frames held for their crops now."""
        return len(self._kept)

    def add(self, frame: Frame, masks: Masks2D | None = None) -> None:
        """Adds the next frame (in stream order: ``frame.index`` increases).

        Args:
            frame: the posed RGB-D frame.
            masks: its 2D masks at colour resolution; None = the segmenter's.

        Raises:
            InputError: no masks and no segmenter, frame indices not increasing, or what the
                stages raise for bad input.
        """
        start = time.perf_counter()
        why = self._unusable(frame)
        if why:
            self.num_frames += 1
            self.skipped.append(frame.name)
            log.warning("%s: frame %s %s: skipped", self.name, frame.name, why)
            return
        if self._last_index is not None and frame.index <= self._last_index:
            raise InputError(
                f"{self.name}: frame {frame.name} has index {frame.index}, not after the last "
                f"frame's {self._last_index}; live frames come in stream order"
            )
        if masks is None:
            if self.segmenter is None:
                raise InputError("LiveMapper.add got no masks and has no segmenter")
            masks = self.segmenter(frame)
        self._last_index = frame.index
        self.num_frames += 1
        keep = copy.copy(frame) if self.embed is not None else None  # before colour is decoded
        on_dev, masks_dev = frame.to(self.device), masks.to(self.device)
        if self.cloud is not None:
            self._grow(on_dev)
        self._builder.step([on_dev], [masks_dev], self.points)
        if keep is not None:
            self._kept[frame.index] = _Kept(keep.to("cpu"), masks.to("cpu"))
            self._prune()
        self.seconds += time.perf_counter() - start

    def _grow(self, frame: Frame) -> None:
        """Integrates the frame's depth into the cloud: its samples where the cloud, rendered
        in this camera, has no surface within ``cloud.surface_tol``."""
        cloud, depth = self.cloud, self.pipeline.depth
        assert cloud is not None
        known = None
        if cloud.num_points and cloud.surface_tol is not None:
            depth.prepare_cloud(cloud.points, cloud.voxel)
            known = depth.synthetic(cloud.points, [frame])[0]  # (H, W)
        cloud.integrate(frame.depth, frame.K, frame.cam_to_world, frame.rgb, frame.rgb_K, known)
        depth.prepare_cloud(cloud.points, cloud.voxel)
        if self.mesh is not None:
            self.mesh.integrate(frame.depth, frame.K, frame.cam_to_world, frame.rgb, frame.rgb_K)

    @staticmethod
    def _unusable(frame: Frame) -> str:
        if not bool(torch.isfinite(frame.cam_to_world).all()):
            return "has a non-finite pose (untracked)"
        if not bool((frame.depth > 0).any()):
            return "has no valid depth"
        return ""

    def _prune(self) -> None:
        """Drops kept frames and cached features no held group has as its best view."""
        held = set(self._merger.best_frames().tolist())
        for f in [f for f in self._kept if f not in held]:
            del self._kept[f]
        for key in [k for k in self._features if k[0] not in held]:
            del self._features[key]

    def _cloud_scene(self) -> Scene:
        assert self.cloud is not None
        return Scene(
            self.name,
            self.cloud.points,
            self.cloud.colors,
            None,
            ListFrameSource([]),
            meta={"live": "grown", "voxel": self.cloud.voxel},
        )

    def _mesh_scene(self) -> tuple[Scene, Tensor]:
        """The grown mesh as a scene (on the mapper's device) and the (M,) nearest cloud point
        of each vertex (-1 farther than ``mesh_carry``)."""
        assert self.cloud is not None and self.mesh is not None
        mesh = self.mesh.extract()
        _, source = nearest_within(self.cloud.points, mesh.points, self.mesh_carry)
        scene = Scene(
            self.name,
            mesh.points,
            mesh.colors,
            mesh.faces,
            ListFrameSource([]),
            meta={"live": "grown mesh", "voxel": self.mesh.voxel},
        )
        return scene.to(self.device), source.to(self.device)

    def snapshot(self) -> InstanceMap:
        """The ``InstanceMap`` of every frame added so far (the stream stays open); it is also
        kept as ``latest``, which ``query`` answers on.

        Raises:
            InputError: no usable frame was added yet.
        """
        if self.num_frames == len(self.skipped):
            raise InputError(f"{self.name}: no frame with valid depth and pose was added yet")
        p = self.pipeline
        if self.cloud is None:
            scene, superpoints = self._builder.on_device, self._builder.superpoints
            assert scene is not None and superpoints is not None
            groups = self._merger.current(superpoints.superpoint)
        elif self.mesh is not None:  # the map on the mesh fused beside the cloud
            scene, source = self._mesh_scene()
            superpoints = p.superpoints.run(scene)
            groups = carry_groups(self._merger.current(), source, self.cloud.num_points)
        else:
            scene = self._cloud_scene()
            superpoints = p.superpoints.run(scene, view_dirs=self.cloud.view_dirs)
            groups = self._merger.current(superpoints.superpoint)
        trace, best = self._builder.assemble(scene.points, superpoints, groups)
        merged, post = trace.merged, trace.post
        imap = instance_map(
            self.scene if self.cloud is None else scene.to("cpu"),
            post.point_instance,
            best,
            {
                "pipeline": f"{p.name}-live",
                "prior": self.cloud is None,
                "num_frames": self.num_frames,
                "num_groups": merged.num_groups,
                "num_superpoints": superpoints.num_superpoints,
                "device": str(self.device),
                **({} if self.mesh is None else {"grown": "mesh"}),
            },
        )
        if self.embed is not None:
            imap.features = self._embed(imap)
        self.latest = imap
        return imap

    def _embed(self, imap: InstanceMap) -> Tensor:
        """(K, C) features: cached ones for (best frame, best mask) pairs seen before, the rest
        cut from the kept frames and encoded now (as ``EmbedStage`` does offline)."""
        stage = self.embed
        assert stage is not None
        k = imap.num_instances
        keys = list(zip(imap.best_view.tolist(), imap.best_label.tolist()))
        # a mask crop depends on the (frame, mask) alone; a points' box on the instance's points
        cacheable = [stage.crop != "points" and lab >= 1 and f >= 0 for f, lab in keys]
        need = [i for i in range(k) if not (cacheable[i] and keys[i] in self._features)]
        out = torch.zeros((k, stage.encoder.dim), dtype=torch.float32)
        if need:
            vc = best_view_crops(
                imap,
                _KeptFrames(self._kept),
                instance_ids=torch.tensor(need, dtype=torch.int64),
                levels=stage.levels,
                expand=stage.expand,
                min_points=stage.min_points,
                depth_tolerance=stage.depth_tolerance,
                shrink=stage.encoder.shrink,
                crop=stage.crop,
                segmenter=lambda frame: self._kept[frame.index].masks,
            )
            feats = torch.nn.functional.normalize(stage.encode_crops(vc.crops), dim=-1)
            out = torch.nn.functional.normalize(scatter_sum(feats, vc.instance, k), dim=-1)
            self.embedded += len(need)
        for i in range(k):
            if cacheable[i]:
                if keys[i] in self._features:
                    out[i] = self._features[keys[i]]
                else:
                    self._features[keys[i]] = out[i].clone()
        return out

    def query(
        self, texts: list[str], top_k: int = 5, encoder: TextEncoder | None = None
    ) -> list[list[QueryHit]]:
        """The instances of the latest snapshot best matching each text.

        Args:
            texts: query texts, e.g. ``["a water purifier"]``.
            top_k: hits per text.
            encoder: the CLIP text encoder; None = the embed stage's.

        Raises:
            InputError: no snapshot yet, or no embed stage and no encoder.
        """
        if self.latest is None:
            raise InputError(f"{self.name}: no snapshot yet; call snapshot() before query()")
        if encoder is None:
            if self.embed is None:
                raise InputError("LiveMapper.query needs an embed stage (embed=clip)")
            encoder = self.embed.encoder
        return query_map(self.latest, texts, encoder, top_k)


def carry_to(imap: InstanceMap, scene: Scene, max_distance: float = 0.05) -> InstanceMap:
    """The map carried onto another cloud (a grown live map onto the ground-truth mesh):
    each of ``scene``'s points takes the instance of its nearest map point, none (-1) when that
    point is farther than ``max_distance`` metres (a part of the room the stream never saw).

    Instances keep their ids, scores, best views and features, so an instance can end up with
    no point (its points all nearest to other instances' points).
    """
    from scipy.spatial import cKDTree

    if not max_distance > 0:
        raise InputError(f"max_distance must be > 0 metres; got {max_distance}")
    target = scene.points.cpu().numpy()
    dist, nearest = cKDTree(imap.points.cpu().numpy()).query(target, k=1, workers=-1)
    inst = imap.point_instance[torch.from_numpy(nearest).long()]
    inst[torch.from_numpy(dist > max_distance)] = -1
    return InstanceMap(
        scene_name=scene.name,
        points=scene.points.cpu(),
        colors=scene.colors.cpu(),
        point_instance=inst,
        scores=imap.scores,
        features=imap.features,
        best_view=imap.best_view,
        best_label=imap.best_label,
        config=imap.config,
        provenance={**imap.provenance, "carried_to": scene.name, "max_distance": max_distance},
    )


def gt_on(points: Tensor, scene: Scene) -> Tensor:
    """(P,) int64 the scene's GT ids on the cloud ``points`` (P, 3): as they are when it is the
    scene's own cloud; else each point's nearest scene point's id (the ground truth of a grown
    live cloud, as the viewer shows it and the quality experiment's ceiling scores it)."""
    gt = scene.gt.instance_ids.cpu()
    points = points.cpu()
    if points.shape == scene.points.shape and torch.equal(points, scene.points.cpu()):
        return gt
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(scene.points.cpu().numpy()).query(points.numpy(), workers=-1)
    return gt[torch.from_numpy(nearest).long()]


def observed_points(scene: Scene, depth_tolerance: float = 0.05) -> Tensor:
    """(N,) bool: the scene's points some frame's raw depth saw (projected inside the image,
    in front, within ``depth_tolerance`` metres of the depth at their pixel: the lift's test,
    ``ovmap.ops.lift.depth_visible``, in float64).

    A live map without a prior can only hold what the depth saw; a synthetic scene's mesh also
    has surfaces no frame saw (under and behind objects), which the offline map reaches through
    the mesh's superpoints. Scoring both maps on the observed points compares what both could
    see (``experiments/live_quality.py``).
    """
    points = scene.points.cpu().to(torch.float64)
    seen = torch.zeros(points.shape[0], dtype=torch.bool)
    for frame in scene.frames:
        pose = frame.cam_to_world.to(torch.float64)
        if not bool(torch.isfinite(pose).all()):
            continue
        visible, _ = depth_visible(
            points, frame.K[None], pose[None], frame.depth[None], depth_tolerance
        )
        seen |= visible[0]
    return seen
