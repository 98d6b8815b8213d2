"""The MaskClustering stage: MaskClustering as released, from 2D masks to its objects."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.ops import maskclustering as mc
from ovmap.ops.consensus import (
    CONSENSUS_THRESHOLD,
    CONTAINED_THRESHOLD,
    DISAPPEAR_POINTS,
    UNDERSEGMENT_THRESHOLD,
    VISIBLE_THRESHOLD,
    check_consensus_args,
    cluster_masks,
    observe_masks,
)
from ovmap.ops.groups import BestView, Groups
from ovmap.stages.lift import labels_on_depth_grid
from ovmap.utils.params import DepthScale, Fraction, Int, Range, Share, checked, choices

FiniteMetres = Annotated[float, Range(gt=0, finite=True, what="metres")]

MaskGrid = Literal["released", "intrinsics"]
MASK_GRIDS = choices(MaskGrid)
"""``merge.mask_grid``: how a colour-grid mask reaches the depth grid."""


def released_nearest_resize(labels: Tensor, size: tuple[int, int]) -> Tensor:
    """(H, W) ``labels`` resized as OpenCV's ``INTER_NEAREST`` resizes them (the release's
    ``get_segmentation(align_with_depth=True)``): source pixel ``floor(dst · src / dst)`` per
    axis, top-left aligned, no intrinsics.

    Example:
        >>> released_nearest_resize(torch.arange(6).reshape(2, 3), (1, 2)).tolist()
        [[0, 1]]
    """
    h, w = labels.shape
    rows = np.minimum(np.floor(np.arange(size[0]) * (h / size[0])).astype(np.int64), h - 1)
    cols = np.minimum(np.floor(np.arange(size[1]) * (w / size[1])).astype(np.int64), w - 1)
    return labels[torch.from_numpy(rows)][:, torch.from_numpy(cols)]


REPRESENTATIVES = 5
"""Masks of an object its features are made from (the release's ``find_represent_mask``)."""


def representative(
    masks: list[tuple[int, int, float]], k: int = REPRESENTATIVES
) -> list[tuple[int, int, float]]:
    """An object's ``k`` masks of highest coverage, ties in list order (a stable sort, as the
    release sorts its ``mask_list``).

    Example:
        >>> representative([(0, 1, 0.2), (3, 2, 0.9), (5, 1, 0.2)], k=2)
        [(3, 2, 0.9), (0, 1, 0.2)]
    """
    return sorted(masks, key=lambda m: -m[2])[:k]


@dataclass
class MaskClusteringResult:
    """What the stage hands on (and the pipeline keeps as its ``trace``).

    Attributes:
        claims: (frame index, 2D mask id) → the scene points that mask claimed (ascending);
            the frame index is ``Frame.index``, its position in the scene's frames.
        nodes: each final cluster's masks as (frame index, 2D mask id), in cluster order.
        objects: each object's scene points (ascending; objects may overlap), in output order.
        object_masks: each object's masks as (frame index, 2D mask id, coverage of its piece).
        num_masks: masks that survived the back-projection.
        num_undersegmented: of them, how many the graph found under-segmented.
    """

    claims: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    nodes: list[list[tuple[int, int]]] = field(default_factory=list)
    objects: list[np.ndarray] = field(default_factory=list)
    object_masks: list[list[tuple[int, int, float]]] = field(default_factory=list)
    num_masks: int = 0
    num_undersegmented: int = 0


class MaskClusteringStage:
    """MaskClustering as released (``PKU-EPIC/MaskClustering``; ``ovmap.ops.maskclustering``
    and ``ovmap.ops.consensus``): each frame's masks back-projected and claimed on the scene
    points, the view-consensus graph and its iterative clustering, the DBSCAN split, the
    detection-ratio point filter and the removal of contained objects.

    Streaming use (``MaskClusteringPipeline``): ``grid = stage.prepare(points)``, then
    ``stage.add(grid, labels, depth, K, c2w)`` per frame in order, then ``stage.finish(points)``.

    Args:
        visible_threshold, contained_threshold, undersegment_threshold, consensus_threshold:
            the release's ScanNet config (0.3, 0.8, 0.3, 0.9; ScanNet++: 0.4, 0.7, 0.2, 1).
        disappear_points: labelled points that make a mask visible regardless (500).
        point_filter: detection ratio a point must exceed (0.5).
        coverage: share of a mask's points that must claim a scene point (0.3).
        radius: ball-query radius and down-sampling voxel, metres (0.03).
        few_points: fewest points a mask keeps (25); depth_trunc: metres (20).
        overlap: share inside another that drops an object (0.8).
        depth_scale: the depth re-read as ``round(d · scale) / scale`` in float64, as the
            release divides its uint16 PNGs (ScanNet 1000); None = as given.
        mask_grid: ``released`` (OpenCV nearest resize to the depth size, the release's) or
            ``intrinsics`` (through both intrinsics, pixel centres: ovmap's lift).
    """

    @checked("merge")
    def __init__(
        self,
        visible_threshold: Fraction = VISIBLE_THRESHOLD,
        contained_threshold: Fraction = CONTAINED_THRESHOLD,
        undersegment_threshold: Fraction = UNDERSEGMENT_THRESHOLD,
        consensus_threshold: Share = CONSENSUS_THRESHOLD,
        disappear_points: Int = DISAPPEAR_POINTS,
        point_filter: Fraction = mc.POINT_FILTER,
        coverage: Fraction = mc.COVERAGE,
        radius: FiniteMetres = mc.RADIUS,
        few_points: Annotated[int, Range(ge=1)] = mc.FEW_POINTS,
        depth_trunc: FiniteMetres = mc.DEPTH_TRUNC,
        overlap: Fraction = mc.OVERLAP,
        depth_scale: DepthScale | None = 1000.0,
        mask_grid: MaskGrid = "released",
    ):
        args = check_consensus_args(
            visible_threshold,
            contained_threshold,
            undersegment_threshold,
            consensus_threshold,
            disappear_points,
        )
        self.visible_threshold, self.contained_threshold = args[0], args[1]
        self.undersegment_threshold, self.consensus_threshold = args[2], args[3]
        self.disappear_points = args[4]
        self.point_filter = float(point_filter)
        self.coverage = float(coverage)
        self.overlap = float(overlap)
        self.radius, self.few_points, self.depth_trunc = float(radius), few_points, depth_trunc
        self.depth_scale, self.mask_grid = depth_scale, mask_grid
        self._frames: list[tuple[int, mc.FrameClaims]] = []

    def depth_labels(self, masks: Masks2D, frame: Frame) -> Tensor:
        """(H, W) the frame's mask ids on its depth grid, as ``mask_grid`` says: OpenCV's
        nearest resize (``released``) or ovmap's lift's resampling (``intrinsics``)."""
        if self.mask_grid == "released" and tuple(masks.labels.shape) != frame.image_size:
            return released_nearest_resize(masks.labels.cpu(), frame.image_size)
        return labels_on_depth_grid(masks, frame)

    def prepare(self, points: Tensor) -> mc.SceneGrid:
        """Starts a scene: its ball-query grid."""
        self._frames = []
        return mc.scene_grid(points, self.radius)

    def add(
        self,
        grid: mc.SceneGrid,
        labels: Tensor,
        depth: Tensor,
        K: Tensor,
        c2w: Tensor,
        frame_index: int | None = None,
    ) -> None:
        """One frame's masks (``labels`` (H, W) on the depth grid, ``depth`` (H, W), ``K``
        (3, 3), ``c2w`` (4, 4)) back-projected and claimed; ``frame_index`` names the frame
        in the records (None = the number of frames added before it)."""
        index = len(self._frames) if frame_index is None else int(frame_index)
        if self._frames and index <= self._frames[-1][0]:
            raise InputError(
                f"MaskClusteringStage.add: frame {index} after frame {self._frames[-1][0]}"
            )
        claims = mc.frame_claims(
            grid,
            labels.cpu(),
            depth.cpu(),
            K.cpu(),
            c2w.cpu(),
            self.depth_scale,
            self.depth_trunc,
            self.few_points,
            self.radius,
            self.radius,
            self.coverage,
        )
        self._frames.append((index, claims))

    def finish(self, points: Tensor) -> MaskClusteringResult:
        """The graph, the clustering and the post-processing of every frame added."""
        result = MaskClusteringResult()
        frame_groups, mask_frame, mask_key, mask_points = [], [], [], []
        seen_l, seen_f = [], []
        for t, (index, fc) in enumerate(self._frames):  # t: position among the frames added
            for m, pts in zip(fc.mask_ids, fc.points):
                result.claims[(index, m)] = pts
                mask_frame.append(t)
                mask_key.append((index, m))
                mask_points.append(pts)
            g = len(fc.mask_ids)
            point = np.concatenate(fc.points) if g else np.zeros(0, np.int64)
            group = np.repeat(np.arange(g), [p.shape[0] for p in fc.points]).astype(np.int64)
            frame_groups.append(
                Groups(
                    torch.from_numpy(point),
                    torch.from_numpy(group),
                    torch.ones(point.shape[0], dtype=torch.int64),
                    BestView(
                        torch.ones(g),
                        torch.full((g,), t),
                        torch.tensor(fc.mask_ids, dtype=torch.int64),
                    ),
                )
            )
            union = np.unique(point)
            seen_l.append(union)
            seen_f.append(np.full(union.shape[0], t, dtype=np.int64))
        result.num_masks = len(mask_points)
        if not mask_points:
            return result
        obs = observe_masks(
            frame_groups,
            self.visible_threshold,
            self.contained_threshold,
            self.undersegment_threshold,
            self.disappear_points,
        )
        result.num_undersegmented = int(obs.undersegmented.sum())
        nodes = cluster_masks(obs, self.consensus_threshold)
        seen, seen_frames = np.concatenate(seen_l), np.concatenate(seen_f)
        xyz = points.detach().cpu().to(torch.float64).numpy()
        frame_of = np.asarray(mask_frame, dtype=np.int64)
        objects: list[mc.MCObject] = []
        for node in nodes:
            result.nodes.append([mask_key[m] for m in node.tolist()])
            node_frames = np.nonzero(obs.visible_frame[node].any(0))[0]
            objects += mc.split_and_filter(
                node, node_frames, mask_points, frame_of, seen, seen_frames, xyz, self.point_filter
            )
        for i in mc.remove_contained(objects, self.overlap):
            result.objects.append(objects[i].points)
            result.object_masks.append([(*mask_key[m], cover) for m, cover in objects[i].masks])
        self._frames = []
        return result

    def __call__(
        self, points: Tensor, labels: Tensor, depth: Tensor, K: Tensor, cam_to_world: Tensor
    ) -> MaskClusteringResult:
        """The whole merge of B frames at once: ``labels`` and ``depth`` (B, H, W), ``K``
        (B, 3, 3), ``cam_to_world`` (B, 4, 4), on the (N, 3) scene ``points``."""
        grid = self.prepare(points)
        for b in range(depth.shape[0]):
            self.add(grid, labels[b], depth[b], K[b], cam_to_world[b])
        return self.finish(points)

    def __repr__(self) -> str:
        return (
            f"MaskClusteringStage(consensus={self.consensus_threshold}, "
            f"point_filter={self.point_filter}, radius={self.radius})"
        )
