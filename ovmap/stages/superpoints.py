"""The superpoint stage: one segment id per scene point, from the mesh, a segs.json or nothing."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from torch import Tensor

from ovmap.data.types import Scene
from ovmap.errors import InputError
from ovmap.ops.superpoints import TieOrder, relabel_segments, segment_cloud, segment_mesh
from ovmap.utils.params import Count, Range, checked, choices

SuperpointMethod = Literal["felzenszwalb", "felzenszwalb_cloud", "precomputed", "none"]
SUPERPOINT_METHODS = choices(SuperpointMethod)


@dataclass
class Superpoints:
    """What the superpoint stage hands on: one superpoint id per scene point.

    Attributes:
        superpoint: (N,) int64 superpoint of each point, contiguous 0..S-1 in order of first
            appearance.
        num_superpoints: S (0 for a scene without points).
    """

    superpoint: Tensor
    num_superpoints: int

    @staticmethod
    def of(superpoint: Tensor) -> Superpoints:
        """The record of contiguous ids ``superpoint`` (N,), S counted from them."""
        return Superpoints(superpoint, int(superpoint.max()) + 1 if superpoint.numel() else 0)


class SuperpointStage:
    """Superpoints of a scene as contiguous ids 0..S-1 (S superpoints).

    Args:
        method: ``felzenszwalb`` segments the scene's mesh like ScanNet's Segmentator
            (``ovmap.ops.superpoints.segment_mesh``); ``felzenszwalb_cloud`` segments the cloud
            without a mesh, on a ``knn`` nearest-neighbour graph with PCA normals
            (``segment_cloud``: for clouds without faces, and for live maps grown from the
            frames); ``precomputed`` takes the scene's own
            segments (ScanNet's ``segs.json``, ``scene.superpoints``); ``none`` makes every
            point its own superpoint (voting then keeps the merged groups as they are).
        k_thresh: Felzenszwalb's k (``felzenszwalb`` only); OV-MAP uses 0.05.
        seg_min_verts: minimum segment size in vertices (both Felzenszwalb methods).
        knn: neighbours per point of ``felzenszwalb_cloud``'s graph and normals.
        color_weight: ``felzenszwalb_cloud`` only: weight of the colour difference added to
            each edge (``segment_cloud``); 0 = normals alone.
        tie_order: ``felzenszwalb`` only: the order of edges of exactly equal weight.
            ``stable`` keeps face order; ``std_sort`` is GCC libstdc++'s ``std::sort`` order, so
            the segments equal the Segmentator binary's (built with g++) on ties too.

    Raises:
        InputError: unknown method (the message lists the valid ones) or bad parameters.

    Example:
        >>> from ovmap.data.types import ListFrameSource
        >>> pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
        >>> scene = Scene("s", pts, torch.zeros(4, 3, dtype=torch.uint8),
        ...               torch.tensor([[0, 1, 2], [1, 3, 2]]), ListFrameSource([]))
        >>> SuperpointStage(seg_min_verts=1)(scene).tolist()
        [0, 0, 0, 0]
        >>> SuperpointStage("none")(scene).tolist()
        [0, 1, 2, 3]
    """

    @checked("superpoints")
    def __init__(
        self,
        method: SuperpointMethod = "felzenszwalb",
        k_thresh: Annotated[float, Range(ge=0, finite=True)] = 0.05,
        seg_min_verts: Count = 20,
        knn: Annotated[int, Range(ge=2)] = 16,
        color_weight: Annotated[float, Range(ge=0, finite=True)] = 0.0,
        tie_order: TieOrder = "stable",
    ):
        self.color_weight = float(color_weight)
        self.tie_order = tie_order
        self.method = method
        self.k_thresh = float(k_thresh)
        self.seg_min_verts = seg_min_verts
        self.knn = knn

    def run(self, scene: Scene, view_dirs: Tensor | None = None) -> Superpoints:
        """The scene's ``Superpoints`` (ids and S)."""
        return Superpoints.of(self(scene, view_dirs))

    def __call__(self, scene: Scene, view_dirs: Tensor | None = None) -> Tensor:
        """(N,) int64 superpoint id per scene point, 0..S-1 in order of first appearance
        (``run`` gives them with S as a ``Superpoints`` record).

        ``view_dirs`` (N, 3), for ``felzenszwalb_cloud`` only: where each point was seen from
        (a live cloud's ``VoxelCloud.view_dirs``); the normals are then oriented and convex
        edges weighted as the Segmentator does (``segment_cloud``)."""
        if self.method == "felzenszwalb":
            if scene.faces is None or scene.faces.numel() == 0:
                raise InputError(
                    f"scene {scene.name}: superpoints=felzenszwalb needs a mesh with faces; this "
                    "scene has a bare cloud (no faces); use superpoints=felzenszwalb_cloud, "
                    "precomputed or none",
                    path=scene.meta.get("mesh"),
                )
            return segment_mesh(
                scene.points,
                scene.faces,
                self.k_thresh,
                self.seg_min_verts,
                relabel=True,
                tie_order=self.tie_order,
            )
        if self.method == "felzenszwalb_cloud":
            return segment_cloud(
                scene.points,
                self.knn,
                self.k_thresh,
                self.seg_min_verts,
                view_dirs=view_dirs,
                colors=scene.colors,
                color_weight=self.color_weight,
            )
        if self.method == "precomputed":
            if scene.superpoints is None:
                raise InputError(
                    "superpoints=precomputed needs the scene's segs.json (scene.superpoints is None)"
                )
            return relabel_segments(scene.superpoints.to(scene.points.device))
        return torch.arange(scene.num_points, device=scene.points.device)

    def __repr__(self) -> str:
        return (
            f"SuperpointStage(method={self.method!r}, k_thresh={self.k_thresh}, "
            f"seg_min_verts={self.seg_min_verts}, knn={self.knn}, "
            f"color_weight={self.color_weight}, tie_order={self.tie_order!r})"
        )
