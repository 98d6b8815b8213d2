"""The lift stages: a batch of frames' 2D masks → 3D masks on the scene cloud, with scores.

``LiftStage`` (``lift=projection``) projects the cloud into the frames; ``UnprojectLiftStage``
(``lift=unproject``) unprojects the pixels (paper Sec. III-A) with the released code's per-frame
cleanup as options. Both give a ``LiftResult`` whose masks are scored by eq. 5
(``ovmap.ops.lift.mask_scores``, the one place that computes it); ``groups_per_frame`` turns it
into the merge tree's leaves, each group carrying its mask's ``BestView``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated

import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.ops.groups import BestView, Groups, make_groups
from ovmap.ops.image import resample_labels
from ovmap.ops.lift import (
    LiftedMasks,
    MaskFilter,
    Precision,
    VoxelOrder,
    keep_masks,
    lift_masks_by_projection,
    lift_masks_by_unprojection,
    mask_scores,
)
from ovmap.utils.params import Backend, DepthScale, Metres, Range, checked


def labels_on_depth_grid(masks: Masks2D, frame: Frame) -> Tensor:
    """(H, W) labels of ``masks`` (colour grid) on ``frame``'s depth grid (pixel-centre aligned,
    through the colour and depth intrinsics when the grids differ). The result is kept on
    ``masks`` (``Masks2D.grids``), so the read-ahead threads can compute it beforehand."""
    if tuple(masks.labels.shape) == frame.image_size:
        return masks.labels
    key = (
        frame.image_size,
        tuple(frame.color_K.flatten().tolist()),
        tuple(frame.K.flatten().tolist()),
    )
    hit = masks.grids.get(key)
    if hit is None or hit.device != masks.labels.device:
        hit = masks.grids[key] = resample_labels(
            masks.labels, frame.image_size, frame.color_K, frame.K
        )
    return hit


@dataclass
class LiftResult:
    """What a lift stage hands on: a batch's 3D masks on P, each with its eq. 5 score and frame.

    Masks of all the batch's frames are numbered 0..G-1 in (frame, 2D label) order. Each mask is
    a best-view candidate (paper eq. 5, scored by ``ovmap.ops.lift.mask_scores``, the one place
    that computes it): ``best`` gives the ``BestView`` records the merge carries.

    Attributes:
        lifted: the packed (point, mask) pairs (``ovmap.ops.lift.LiftedMasks``):
            ``point_idx`` / ``mask_idx`` (E,) int64 entries, ``mask_frame`` (G,) int64 batch
            position, ``mask_label`` (G,) int64 2D mask id (1..M), ``pixel_count`` /
            ``point_count`` (G,) int64.
        scores: (G,) float32 α · pixels + β · points (eq. 5).
        frame_index: (G,) int64 index of each mask's frame in the scene.
        confidence: (G,) float32 each mask's 2D confidence (``Masks2D.scores``), or None.
    """

    lifted: LiftedMasks
    scores: Tensor
    frame_index: Tensor
    confidence: Tensor | None = None

    @property
    def best(self) -> BestView:
        """(G records) each mask as its own best view: score, scene frame and 2D label.

        Example:
            >>> t = torch.tensor
            >>> lm = LiftedMasks(t([3]), t([0]), t([0]), t([2]), t([9]), t([1]))
            >>> LiftResult(lm, t([10.0]), t([30])).best.label.tolist()
            [2]
        """
        return BestView(
            self.scores.to(torch.float32),
            self.frame_index.long(),
            self.lifted.mask_label.long(),
            None if self.confidence is None else torch.ones_like(self.frame_index.long()),
            None if self.confidence is None else self.confidence.to(torch.float32),
        )


def mask_confidences(masks: list[Masks2D], lifted: LiftedMasks, device) -> Tensor:
    """(G,) float32 2D confidence of each lifted mask: ``masks[frame].scores[label - 1]``."""
    scores = torch.cat([m.scores.to(device, torch.float32) for m in masks])
    offsets = torch.tensor(
        [0] + [m.num_masks for m in masks[:-1]], dtype=torch.int64, device=device
    ).cumsum(0)
    return scores[offsets[lifted.mask_frame.long()] + lifted.mask_label.long() - 1]


class _BatchLift:
    """What both lift stages share: stacking a batch, the min-points cut and the scores."""

    alpha: float
    beta: float
    min_points: int

    def _lift(
        self, points: Tensor, labels: Tensor, depth: Tensor, K: Tensor, c2w: Tensor
    ) -> LiftedMasks:
        raise NotImplementedError

    def __call__(
        self,
        points: Tensor,
        frames: list[Frame],
        masks: list[Masks2D],
        depths: list[Tensor] | None = None,
    ) -> LiftResult:
        """Lifts a batch of frames.

        Args:
            points: (N, 3) scene cloud.
            frames: B frames of the batch (same depth size).
            masks: their B label images (colour resolution; sampled onto the depth grid through
                the colour and depth intrinsics, ``ovmap.ops.image.resample_labels``).
            depths: optional B (H, W) depths to use instead of the frames' raw depth.

        Returns:
            The batch's ``LiftResult``: masks under ``min_points`` points dropped, the rest
            scored by eq. 5 (``mask_scores``) with their frames' scene indices.
        """
        if len(frames) != len(masks):
            raise InputError(f"got {len(frames)} frames but {len(masks)} mask sets")
        size = frames[0].image_size
        if any(f.image_size != size for f in frames):
            raise InputError("all frames of a lift batch must share the depth size")
        depth = torch.stack(depths if depths is not None else [f.depth for f in frames])
        labels = torch.stack([labels_on_depth_grid(m, f) for m, f in zip(masks, frames)])
        K = torch.stack([f.K for f in frames]).to(points.dtype)
        c2w = torch.stack([f.cam_to_world for f in frames]).to(points.dtype)
        lifted = self._lift(points, labels, depth.to(points.dtype), K, c2w)
        if self.min_points > 1:
            lifted = keep_masks(lifted, lifted.point_count >= self.min_points)
        scores = mask_scores(lifted.pixel_count, lifted.point_count, self.alpha, self.beta)
        index = torch.tensor([f.index for f in frames], dtype=torch.int64, device=points.device)
        return LiftResult(
            lifted, scores, index[lifted.mask_frame], mask_confidences(masks, lifted, points.device)
        )


class LiftStage(_BatchLift):
    """Lifts each frame's masks onto P by projecting P into the frame (depth-consistency test).

    Args:
        depth_tolerance: metres between a point's depth and the pixel's depth to attach (3 cm).
        alpha: weight of the 2D pixel count in the mask score.
        beta: weight of the 3D point count in the mask score.
        min_points: masks attaching fewer points are dropped.
        backend: ``auto`` (the numba kernel on the CPU, tensor ops on a GPU), ``numba`` or
            ``torch`` (``ovmap.ops.lift.lift_masks_by_projection``).
    """

    @checked("lift")
    def __init__(
        self,
        depth_tolerance: Metres = 0.03,
        alpha: float = 1.0,
        beta: float = 1.0,
        min_points: int = 1,
        backend: Backend = "auto",
    ):
        self.backend = backend
        self.depth_tolerance = depth_tolerance
        self.alpha = alpha
        self.beta = beta
        self.min_points = min_points

    def _lift(
        self, points: Tensor, labels: Tensor, depth: Tensor, K: Tensor, c2w: Tensor
    ) -> LiftedMasks:
        backend = self.backend if points.device.type == "cpu" else "auto"
        return lift_masks_by_projection(
            points, labels, depth, K, c2w, self.depth_tolerance, backend=backend
        )


def as_mask_filter(node: MaskFilter | Mapping | None) -> MaskFilter:
    """The ``MaskFilter`` of a config node (``lift.mask_filter``), its metres as floats; None =
    the released ScanNet settings.

    Example:
        >>> as_mask_filter({"eps": 1, "min_points": 8}).eps
        1.0
    """
    if node is None:
        return MaskFilter()
    if isinstance(node, MaskFilter):
        return node
    if not isinstance(node, Mapping):
        raise InputError(f"lift.mask_filter must be a mapping of settings; got {node!r}")
    values = dict(node)
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(MaskFilter)})
    if unknown:
        raise InputError(f"lift.mask_filter has no setting {', '.join(unknown)}")
    for name in ("eps", "max_median", "min_fraction", "small_eps"):
        value = values.get(name)
        if isinstance(value, int) and not isinstance(value, bool):
            values[name] = float(value)
    return MaskFilter(**values)


class UnprojectLiftStage(_BatchLift):
    """Lifts each frame's masks by unprojecting its pixels and attaching P's points to them.

    The paper's 3D mask generation (Sec. III-A): valid-depth pixels → K⁻¹ → pose → world
    points carrying the mask id; each scene point takes the mask of its nearest pixel point
    within ``radius`` (DESIGN: 1-NN, 3 cm). The defaults are that plain lift; the released
    code's per-frame cleanup is there step by step (``conf/lift/unproject_released.yaml`` turns
    all of it on): voxelization, kNN label smoothing, dropping unlabelled points and the
    size/height/DBSCAN mask filter (``ovmap.ops.lift.filter_frame_masks``). The neighbour
    searches run on the CPU (scipy KD-trees) on any device; their results come back to it.

    Args:
        radius: metres from a scene point to its nearest pixel point to attach (3 cm).
        alpha: weight of the 2D pixel count in the mask score.
        beta: weight of the 3D point count in the mask score.
        min_points: masks attaching fewer points of P are dropped.
        voxel_size: voxelize each frame's cloud, one point per voxel (released: 0.03); None = off.
        smooth_k: kNN label smoothing in each frame's cloud, the point itself left out and
            unlabelled neighbours ignored (released: 20); 0 = off.
        drop_unlabelled: remove pixel points without a mask before attaching (the released
            cleanup keeps only labelled points); False = they stay, and a scene point nearest
            to one joins no mask (the paper's plain lift).
        dbscan: run the released per-mask filter (``mask_filter``): masks need more than
            ``min_points`` points and a median ``median_of`` below ``max_median``, then DBSCAN
            pieces under ``min_fraction`` × the largest are dropped.
        mask_filter: the filter's settings (``ovmap.ops.lift.MaskFilter``, which documents and
            checks each; the config's ``lift.mask_filter`` node); None = the released ScanNet
            ones. Checked whether or not ``dbscan`` is on.
        precision: ``float32`` (ours: tensor ops on the frames' float32 values) or ``float64``
            (the released code's arithmetic: numpy float64 unprojection, so the voxel cells,
            kNN-20, median and DBSCAN see the release's points; the attach takes them as
            float32, as the release's GPU kNN does; ``ovmap.ops.lift.unproject_labels``).
        depth_scale: with ``float64``: the depth images' units per metre (ScanNet 1000), so the
            float32 depth is re-read as the release reads its uint16 PNG (``d / 1000.0``);
            None = the float32 depth as it is.
        voxel_order: the order of a frame's voxelized points: ``pixel`` (ours) or ``hash`` (the
            release's ``Voxelize``: ascending FNV hash of the voxel; it decides DBSCAN's border
            points in the mask filter). Only with ``voxel_size``.
    """

    @checked("lift")
    def __init__(
        self,
        radius: Metres = 0.03,
        alpha: float = 1.0,
        beta: float = 1.0,
        min_points: int = 1,
        voxel_size: Metres | None = None,
        smooth_k: Annotated[int, Range(ge=0, what="(0 = off)")] = 0,
        drop_unlabelled: bool = False,
        dbscan: bool = False,
        mask_filter: MaskFilter | Mapping | None = None,
        precision: Precision = "float32",
        depth_scale: DepthScale | None = None,
        voxel_order: VoxelOrder = "pixel",
    ):
        self.voxel_order = voxel_order
        self.precision = precision
        self.depth_scale = None if depth_scale is None else float(depth_scale)
        self.radius = float(radius)
        self.alpha = alpha
        self.beta = beta
        self.min_points = min_points
        self.voxel_size = None if voxel_size is None else float(voxel_size)
        self.smooth_k = smooth_k
        self.drop_unlabelled = bool(drop_unlabelled)
        settings = as_mask_filter(mask_filter)
        self.mask_filter = settings if dbscan else None

    def _lift(
        self, points: Tensor, labels: Tensor, depth: Tensor, K: Tensor, c2w: Tensor
    ) -> LiftedMasks:
        return lift_masks_by_unprojection(
            points,
            labels,
            depth,
            K,
            c2w,
            self.radius,
            voxel_size=self.voxel_size,
            smooth_k=self.smooth_k,
            mask_filter=self.mask_filter,
            drop_unlabelled=self.drop_unlabelled,
            precision=self.precision,
            depth_scale=self.depth_scale,
            voxel_order=self.voxel_order,
        )


def groups_from_lift(lift_result: LiftResult) -> Groups:
    """Turns a ``LiftResult`` into canonical ``Groups`` (ovmap.ops.merge), one vote per entry.

    Group g is the lift's mask g (masks of all the batch's frames, numbered in (frame, label)
    order); its ``BestView`` is the mask's own (``LiftResult.best``: eq. 5 score, scene frame,
    2D mask id).

    Example:
        >>> t = torch.tensor
        >>> lm = LiftedMasks(t([5, 3, 4]), t([1, 0, 0]), t([0, 0]), t([1, 2]), t([9, 9]), t([2, 1]))
        >>> g = groups_from_lift(LiftResult(lm, t([11.0, 10.0]), t([30, 30])))
        >>> g.point_idx.tolist(), g.group_idx.tolist(), g.best_label.tolist()
        ([3, 4, 5], [0, 0, 1], [1, 2])
    """
    lifted, best = lift_result.lifted, lift_result.best
    groups = make_groups(lifted.point_idx, lifted.mask_idx, best.score, best.frame, best.label)
    return groups._replace(best=best)  # with the masks' support


def groups_per_frame(lift_result: LiftResult, num_frames: int | None = None) -> list[Groups]:
    """Splits a batch's ``LiftResult`` into one ``Groups`` per frame (the merge tree's leaves).

    Args:
        lift_result: as for ``groups_from_lift``; masks are grouped by ``lifted.mask_frame``
            (the batch position, masks numbered in frame order).
        num_frames: B, the batch size; frames without masks give empty groups, so the tree's
            pairing follows the frame order. Defaults to the last frame that has a mask + 1.

    Returns:
        B canonical ``Groups``, group ids restarting at 0 in each.

    Example:
        >>> t = torch.tensor
        >>> lm = LiftedMasks(t([5, 3, 4]), t([1, 0, 0]), t([0, 2]), t([1, 1]), t([9, 9]), t([2, 1]))
        >>> [f.point_idx.tolist() for f in groups_per_frame(LiftResult(lm, t([1.0, 2.0]), t([0, 2])), 3)]
        [[3, 4], [], [5]]
    """
    whole = groups_from_lift(lift_result)
    frame = lift_result.lifted.mask_frame.long()
    if frame.numel() > 1 and bool((frame[1:] < frame[:-1]).any()):
        raise InputError("lifted masks must be numbered in frame order (mask_frame non-decreasing)")
    if num_frames is None:
        num_frames = int(frame.max()) + 1 if frame.numel() else 0
    device = frame.device
    cut = torch.searchsorted(frame, torch.arange(num_frames + 1, device=device))  # (B+1,)
    sizes = whole.sizes()  # (G,) entries of each group (canonical: one run per group)
    ptr = torch.cat([torch.zeros(1, dtype=torch.int64, device=device), torch.cumsum(sizes, 0)])
    cut_l, ptr_l = cut.tolist(), ptr.tolist()
    out = []
    for f in range(num_frames):
        g0, g1 = cut_l[f], cut_l[f + 1]
        e0, e1 = ptr_l[g0], ptr_l[g1]
        out.append(
            Groups(
                whole.point_idx[e0:e1],
                whole.group_idx[e0:e1] - g0,
                whole.votes[e0:e1],
                whole.best.take(torch.arange(g0, g1, device=device)),
            )
        )
    return out
