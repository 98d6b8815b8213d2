"""The post-processing stage: DBSCAN splitting, kNN smoothing and small-instance removal."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from torch import Tensor

from ovmap.ops.postprocess import (
    KnnRule,
    instance_source,
    knn_smooth,
    relabel_instances,
    split_disconnected,
)
from ovmap.utils.params import Count, Metres, Range, Share, checked


@dataclass
class PostprocessResult:
    """What the post-processing stage hands on: the final instances and where they came from.

    Attributes:
        point_instance: (N,) int64 instance per point 0..K-1, -1 = none.
        source: (K,) int64 input label (e.g. merged group) each instance came from; the
            pipeline gives instance k the best view of group ``source[k]``.
    """

    point_instance: Tensor
    source: Tensor


class PostprocessStage:
    """Cleans up voted instances, in this order:

    1. DBSCAN split (``dbscan_eps``; None = off): each disconnected piece of an instance becomes
       its own instance, DBSCAN noise becomes unassigned;
    2. kNN smoothing (``knn_smoothing_k``; 0 = off; the reference uses 80): majority label of
       the k nearest points, which also re-absorbs DBSCAN noise into its neighbours' instance;
    3. removal of instances under ``min_points`` points and renumbering 0..K-1.

    Args:
        dbscan_eps: DBSCAN radius in metres, or None to skip the split.
        dbscan_min_samples: DBSCAN core-point count (self included).
        dbscan_min_fraction: drop pieces smaller than this fraction of their instance's largest
            piece (the reference's per-mask 0.6); None = keep all.
        min_points: smallest instance kept (the reference: 50).
        knn_smoothing_k: neighbours of the smoothing pass, 0 = off.
        knn_rule: ``majority`` (ours: the point itself and unassigned neighbours vote) or
            ``released`` (the released code: self left out, unassigned neighbours ignored, see
            ``ovmap.ops.postprocess.knn_smooth``).
        dbscan_backend: ``auto`` / ``numba`` (a voxel-grid kernel) or ``kdtree`` (one k-d-tree
            radius search; ``ovmap.ops.postprocess.split_disconnected``): the same clusters.
    """

    @checked("postprocess")
    def __init__(
        self,
        dbscan_eps: Metres | None = 0.1,
        dbscan_min_samples: Annotated[int, Range(ge=1)] = 5,
        dbscan_min_fraction: Share | None = None,
        min_points: Count = 50,
        knn_smoothing_k: Count = 0,
        knn_rule: KnnRule = "majority",
        dbscan_backend: Literal["auto", "numba", "kdtree"] = "auto",
    ):
        self.dbscan_eps = dbscan_eps
        self.dbscan_min_samples = dbscan_min_samples
        self.dbscan_min_fraction = dbscan_min_fraction
        self.min_points = min_points
        self.knn_smoothing_k = knn_smoothing_k
        self.knn_rule = knn_rule
        self.dbscan_backend = dbscan_backend

    def run(self, points: Tensor, point_group: Tensor) -> PostprocessResult:
        """Post-processes and tracks each final instance's input label.

        Args:
            points: (N, 3) scene cloud, metres.
            point_group: (N,) int64 label per point (e.g. the vote stage's
                ``VotedGroups.point_group``), -1 = none.
        """
        labels, source = point_group, None
        if self.dbscan_eps is not None:
            labels = split_disconnected(
                points,
                point_group,
                self.dbscan_eps,
                self.dbscan_min_samples,
                self.dbscan_min_fraction,
                backend=self.dbscan_backend,
            )
            source = instance_source(point_group, labels)  # (K',) piece → input label
        if self.knn_smoothing_k > 0:
            labels = knn_smooth(points, labels, self.knn_smoothing_k, self.knn_rule)
        num = int(labels.max()) + 1 if labels.numel() else 0
        point_instance, kept = relabel_instances(labels, max(num, 0), self.min_points)
        return PostprocessResult(point_instance, kept if source is None else source[kept])

    def __call__(self, points: Tensor, point_instance: Tensor) -> Tensor:
        """(N,) int64 post-processed instances 0..K-1 (see ``run`` for their sources)."""
        return self.run(points, point_instance).point_instance
