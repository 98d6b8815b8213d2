"""The post-processing stage: DBSCAN splitting, kNN smoothing and small-instance removal."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from ovmap.errors import InputError
from ovmap.ops.postprocess import (
    KNN_RULES,
    instance_source,
    knn_smooth,
    relabel_instances,
    split_disconnected,
)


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

    def __init__(
        self,
        dbscan_eps: float | None = 0.1,
        dbscan_min_samples: int = 5,
        dbscan_min_fraction: float | None = None,
        min_points: int = 50,
        knn_smoothing_k: int = 0,
        knn_rule: str = "majority",
        dbscan_backend: str = "auto",
    ):
        if dbscan_eps is not None and not dbscan_eps > 0:
            raise InputError(f"postprocess.dbscan_eps must be > 0 metres or None; got {dbscan_eps}")
        if dbscan_min_samples < 1:
            raise InputError(
                f"postprocess.dbscan_min_samples must be >= 1; got {dbscan_min_samples}"
            )
        if dbscan_min_fraction is not None and not 0 < dbscan_min_fraction <= 1:
            raise InputError(
                f"postprocess.dbscan_min_fraction must be in (0, 1] or None; got {dbscan_min_fraction}"
            )
        if min_points < 0:
            raise InputError(f"postprocess.min_points must be >= 0; got {min_points}")
        if knn_smoothing_k < 0:
            raise InputError(f"postprocess.knn_smoothing_k must be >= 0; got {knn_smoothing_k}")
        self.dbscan_eps = dbscan_eps
        self.dbscan_min_samples = dbscan_min_samples
        self.dbscan_min_fraction = dbscan_min_fraction
        self.min_points = min_points
        if knn_rule not in KNN_RULES:
            raise InputError(
                f"postprocess.knn_rule must be one of {'|'.join(KNN_RULES)}; got {knn_rule!r}"
            )
        self.knn_smoothing_k = knn_smoothing_k
        self.knn_rule = knn_rule
        if dbscan_backend not in ("auto", "numba", "kdtree"):
            raise InputError(
                f"unknown postprocess.dbscan_backend {dbscan_backend!r}; valid: auto, numba, kdtree"
            )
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
