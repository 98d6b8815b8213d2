"""CropFormer-like class-agnostic 2D masks simulated from synthetic ground-truth instance images."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Annotated, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ovmap.data.types import Frame, Masks2D, Scene, SceneStream
from ovmap.errors import InputError
from ovmap.ops.image import resample_labels
from ovmap.segment2d.base import Segmenter, format_cache_key
from ovmap.segment2d.precomputed import IdOrder, sort_by_score
from ovmap.synthetic.dataset import make_synthetic_layout
from ovmap.synthetic.objects import class_ids, part_pieces
from ovmap.synthetic.presets import SyntheticPreset
from ovmap.utils.params import Count, Fraction, NonNegative, Positive, Range, checked

PER_FRAME_DEFAULTS = {
    "iid": {"spurious_rate": 1.0, "boundary_prob": 0.5, "boundary_px_max": 3},
    "consistent": {"spurious_rate": 2.0, "boundary_prob": 0.75, "boundary_px_max": 4},
}
"""Each error model's own per-frame rates (used where the argument is ``None``). ``iid``'s are
the segmenter's first ones; ``consistent``'s were calibrated on published figures
(``experiments/calibrate_masks.py``, ``experiments/README.md``): twice the per-frame noise."""

# Independent random streams, so changing one corruption's parameters leaves the others' draws alone.
_STREAMS = ("score", "miss", "merge", "split", "boundary", "spurious")


class SimulatedMasks(NamedTuple):
    """Simulated masks of one frame plus where each mask came from.

    Attributes:
        masks: the ``Masks2D`` (labels (H, W) int32 1..M, scores (M,) float32), ids ordered by
            descending score.
        source_ids: (M,) int64 ground-truth instance id each mask came from (for a merged mask,
            the instance with more pixels); 0 = spurious.
        merged_ids: (M,) int64 the other instance of an under-segmented (merged) mask; 0 = none.
        split: (M,) bool, True for a part of an over-segmented object.
        boundary_px: (M,) int64 boundary change in pixels: > 0 dilated, < 0 eroded, 0 unchanged.
    """

    masks: Masks2D
    source_ids: Tensor
    merged_ids: Tensor
    split: Tensor
    boundary_px: Tensor


def _ascending_ids(sim: SimulatedMasks) -> SimulatedMasks:
    """``sim`` (ids by descending score) renumbered by ascending score, stable (ties keep
    their descending-order ids' order, as ``sort_by_score(..., descending=False)`` of the
    same masks read back), with the provenance in the new order."""
    if sim.masks.num_masks < 2:
        return sim
    order = torch.sort(sim.masks.scores, stable=True).indices  # (M,) old id - 1
    masks = sort_by_score(sim.masks, descending=False)
    return SimulatedMasks(masks, *(t[order.to(t.device)] for t in sim[1:]))


class SimulatedSegmenter(Segmenter):
    """Turns a synthetic frame's ground-truth instance image into CropFormer-like noisy masks.

    Corruptions, applied in this order to the instances visible in the frame:

    1. missed small objects: instances under ``small_frac`` × H·W pixels dropped with
       ``miss_small_prob``;
    2. under-segmentation: pairs of instances that touch in the image (4-neighbour pixel pairs
       whose valid depths differ by < ``merge_depth_tolerance`` m) merged with ``under_prob``; each
       instance joins at most one merge;
    3. over-segmentation: a mask of at least ``over_min_frac`` × H·W pixels split with
       ``over_prob`` into 2..``over_max_parts`` parts, cut perpendicular to a random direction
       or to its principal axis at jittered quantiles (the parts' union is the mask);
    4. boundary noise: with ``boundary_prob`` a mask is eroded or dilated (random sign) by
       ``boundary_px_min``..``boundary_px_max`` px (square structuring element); an erosion that
       would leave fewer than ``min_area`` pixels is skipped;
    5. spurious masks: a Poisson(``spurious_rate``) number of random ellipses/rectangles with
       scores in [``spurious_score_min``, ``spurious_score_max``].

    True masks score in [``score_min``, 1] and lose up to ``split_score_drop``,
    ``merge_score_drop`` and ``boundary_score_drop`` when corrupted. The masks are painted with
    ``Masks2D.from_binary`` (the higher score wins where masks overlap, so a dilation never takes
    pixels from a higher-scored mask); masks left with fewer than ``min_area`` pixels are dropped.

    ``noise`` multiplies every probability (of both models), the spurious rate, the score
    spreads and drops, and the boundary pixel amounts (rounded, at least 1 px when a change happens); ``noise=0``
    gives exactly one mask per visible instance of at least ``min_area`` pixels, equal to its
    pixels, with score 1.0. Randomness comes from generators seeded by (``seed``,
    ``frame.index``), so a frame gives the same masks whenever and in whatever order it is
    segmented.

    That is the ``errors="iid"`` model. ``errors="consistent"`` replaces steps 1–3 and the
    scores by a view-consistent model (``docs/simulated-masks.md``): ``prepare(scene)`` draws
    once per scene each object's granularity (whole / split into its pieces, from
    ``part_pieces`` or planes fixed in the object / merged along the layout's contacts with a
    touching neighbour or its support); a frame keeps it except where a smooth random field of
    the view (direction, distance, visible fraction) falls under a flip probability growing
    with the angle from a reference view, the change of distance and the occlusion. Misses
    follow ``miss_max / (1 + (area / miss_half_frac) ** miss_slope)`` through such a field
    too; boundaries and spurious masks are drawn per frame as in step 4–5; a mask's score is
    ``1 - noise · ((1 - score_top) + score_iou_slope · (1 - IoU) - score_sigma · N(0, 1))``
    clipped to [0, 1], IoU with its best-matching object.

    Args:
        noise: global multiplier of every corruption (>= 0).
        seed: base seed (>= 0).
        min_area: masks under this many pixels are never produced.
        score_min: lowest score of an uncorrupted true mask at noise 1.
        over_prob: probability that a large enough mask is split.
        over_max_parts: most parts of a split (>= 2).
        over_min_frac: smallest mask that may be split, as a fraction of H·W.
        split_score_drop: largest score drop of a part.
        under_prob: probability that a touching, similar-depth pair is merged.
        merge_depth_tolerance: metres; touching pixels must differ by less in depth.
        merge_score_drop: largest score drop of a merged mask.
        boundary_prob: probability of eroding or dilating a mask; ``None``: the error model's
            own (``PER_FRAME_DEFAULTS``).
        boundary_px_min: smallest boundary change in pixels (at noise 1).
        boundary_px_max: largest boundary change in pixels (at noise 1); ``None``: the error
            model's own.
        boundary_score_drop: largest score drop of a mask with a changed boundary.
        miss_small_prob: probability that a small instance is missed.
        small_frac: instances under this fraction of H·W pixels count as small.
        spurious_rate: mean number of spurious masks per frame (at noise 1); ``None``: the
            error model's own.
        spurious_score_min: lowest spurious score.
        spurious_score_max: highest spurious score.
        spurious_size_min: smallest spurious half-size as a fraction of min(H, W).
        spurious_size_max: largest spurious half-size as a fraction of min(H, W).
        errors: ``"iid"`` (every error drawn per frame) or ``"consistent"`` (view-consistent).
        split_prob: consistent: reference probability that a splittable object is split.
        split_min_size: consistent: metres; smallest one-part object cut by planes.
        merge_neighbour_prob: consistent: reference probability of merging touching neighbours.
        merge_support_prob: consistent: reference probability of merging an object with its
            support.
        flip_base: consistent: flip probability at the reference view.
        flip_angle: consistent: flip probability added at 180° from the reference direction.
        flip_distance: consistent: flip probability added per doubling of the distance.
        flip_occlusion: consistent: flip probability added at visible fraction 0.
        view_scale_deg: consistent: direction length scale of the view fields, degrees.
        view_scale_log_distance: consistent: ln-distance length scale of the view fields.
        view_scale_visible: consistent: visible-fraction length scale of the view fields.
        miss_max: consistent: miss probability of a vanishing object.
        miss_half_frac: consistent: image-area fraction missed with probability miss_max / 2.
        miss_slope: consistent: steepness of the miss curve (> 0).
        score_top: consistent: mean score of a perfect mask.
        score_iou_slope: consistent: score lost per unit of IoU lost.
        score_sigma: consistent: standard deviation of the score noise.
        id_order: ``descending`` (default: id 1 the highest score) or ``ascending`` (id 1 the
            lowest, the released OV-MAP code's numbering of CropFormer masks); only the ids
            and the provenance's order change, never a pixel's mask.

    Example:
        >>> ids = torch.zeros(8, 8, dtype=torch.int64); ids[1:4, 1:4] = 3001; ids[5:8, 2:7] = 5001
        >>> frame = Frame(rgb=torch.zeros(8, 8, 3, dtype=torch.uint8), depth=torch.ones(8, 8),
        ...               K=torch.eye(3), cam_to_world=torch.eye(4), index=0, instance_ids=ids)
        >>> masks = SimulatedSegmenter(noise=0.0, min_area=4)(frame)
        >>> masks.scores.tolist(), int(masks.labels.max())
        ([1.0, 1.0], 2)
    """

    name = "simulated"

    @checked("segmenter")
    def __init__(
        self,
        noise: NonNegative = 1.0,
        seed: Count = 0,
        min_area: Annotated[int, Range(ge=1)] = 10,
        score_min: Fraction = 0.75,
        over_prob: Fraction = 0.1,
        over_max_parts: Annotated[int, Range(ge=2)] = 3,
        over_min_frac: NonNegative = 0.01,
        split_score_drop: Fraction = 0.15,
        under_prob: Fraction = 0.15,
        merge_depth_tolerance: NonNegative = 0.05,
        merge_score_drop: Fraction = 0.15,
        boundary_prob: Fraction | None = None,
        boundary_px_min: Annotated[int, Range(ge=1)] = 1,
        boundary_px_max: Annotated[int, Range(ge=1)] | None = None,
        boundary_score_drop: Fraction = 0.05,
        miss_small_prob: Fraction = 0.5,
        small_frac: NonNegative = 0.003,
        spurious_rate: NonNegative | None = None,
        spurious_score_min: Fraction = 0.3,
        spurious_score_max: Fraction = 0.8,
        spurious_size_min: Fraction = 0.03,
        spurious_size_max: Fraction = 0.15,
        errors: Literal["iid", "consistent"] = "iid",
        split_prob: Fraction = 0.25,
        split_min_size: NonNegative = 0.3,
        merge_neighbour_prob: Fraction = 0.3,
        merge_support_prob: Fraction = 0.15,
        flip_base: Fraction = 0.05,
        flip_angle: Fraction = 0.35,
        flip_distance: NonNegative = 0.15,
        flip_occlusion: Fraction = 0.25,
        view_scale_deg: Positive = 40.0,
        view_scale_log_distance: Positive = 0.7,
        view_scale_visible: Positive = 0.5,
        miss_max: Fraction = 0.9,
        miss_half_frac: Fraction = 0.0015,
        miss_slope: Positive = 1.5,
        score_top: Fraction = 0.9,
        score_iou_slope: NonNegative = 0.5,
        score_sigma: NonNegative = 0.2,
        id_order: IdOrder = "descending",
    ):
        self.id_order = id_order
        per_frame = PER_FRAME_DEFAULTS[errors]
        spurious_rate = per_frame["spurious_rate"] if spurious_rate is None else spurious_rate
        boundary_prob = per_frame["boundary_prob"] if boundary_prob is None else boundary_prob
        if boundary_px_max is None:
            boundary_px_max = per_frame["boundary_px_max"]
        if not boundary_px_min <= boundary_px_max:
            raise InputError(
                "segmenter: expected boundary_px_min <= boundary_px_max; "
                f"got {boundary_px_min} and {boundary_px_max}"
            )
        unit = {
            "spurious_score_min": spurious_score_min,
            "spurious_score_max": spurious_score_max,
            "spurious_size_min": spurious_size_min,
            "spurious_size_max": spurious_size_max,
        }
        for low, high in (
            ("spurious_score_min", "spurious_score_max"),
            ("spurious_size_min", "spurious_size_max"),
        ):
            if unit[low] > unit[high]:
                raise InputError(
                    f"segmenter.{low} must be <= segmenter.{high}; got {unit[low]} > {unit[high]}"
                )
        self.noise = float(noise)
        self.seed = int(seed)
        self.min_area = int(min_area)
        self.score_min = float(score_min)
        self.over_prob = float(over_prob)
        self.over_max_parts = int(over_max_parts)
        self.over_min_frac = float(over_min_frac)
        self.split_score_drop = float(split_score_drop)
        self.under_prob = float(under_prob)
        self.merge_depth_tolerance = float(merge_depth_tolerance)
        self.merge_score_drop = float(merge_score_drop)
        self.boundary_prob = float(boundary_prob)
        self.boundary_px_min = int(boundary_px_min)
        self.boundary_px_max = int(boundary_px_max)
        self.boundary_score_drop = float(boundary_score_drop)
        self.miss_small_prob = float(miss_small_prob)
        self.small_frac = float(small_frac)
        self.spurious_rate = float(spurious_rate)
        self.spurious_score_min = float(spurious_score_min)
        self.spurious_score_max = float(spurious_score_max)
        self.spurious_size_min = float(spurious_size_min)
        self.spurious_size_max = float(spurious_size_max)
        self.errors = str(errors)
        self.split_prob = float(split_prob)
        self.split_min_size = float(split_min_size)
        self.merge_neighbour_prob = float(merge_neighbour_prob)
        self.merge_support_prob = float(merge_support_prob)
        self.flip_base = float(flip_base)
        self.flip_angle = float(flip_angle)
        self.flip_distance = float(flip_distance)
        self.flip_occlusion = float(flip_occlusion)
        self.view_scale_deg = float(view_scale_deg)
        self.view_scale_log_distance = float(view_scale_log_distance)
        self.view_scale_visible = float(view_scale_visible)
        self.miss_max = float(miss_max)
        self.miss_half_frac = float(miss_half_frac)
        self.miss_slope = float(miss_slope)
        self.score_top = float(score_top)
        self.score_iou_slope = float(score_iou_slope)
        self.score_sigma = float(score_sigma)
        self._scene: _SceneErrors | None = None  # the consistent model of the prepared scene

    _PARAMS = (
        "noise",
        "seed",
        "min_area",
        "score_min",
        "over_prob",
        "over_max_parts",
        "over_min_frac",
        "split_score_drop",
        "under_prob",
        "merge_depth_tolerance",
        "merge_score_drop",
        "boundary_prob",
        "boundary_px_min",
        "boundary_px_max",
        "boundary_score_drop",
        "miss_small_prob",
        "small_frac",
        "spurious_rate",
        "spurious_score_min",
        "spurious_score_max",
        "spurious_size_min",
        "spurious_size_max",
        "errors",
        "split_prob",
        "split_min_size",
        "merge_neighbour_prob",
        "merge_support_prob",
        "flip_base",
        "flip_angle",
        "flip_distance",
        "flip_occlusion",
        "view_scale_deg",
        "view_scale_log_distance",
        "view_scale_visible",
        "miss_max",
        "miss_half_frac",
        "miss_slope",
        "score_top",
        "score_iou_slope",
        "score_sigma",
    )

    def prepare(self, scene: Scene | SceneStream) -> None:
        """Builds the scene's view-consistent error model (``errors="consistent"``; a no-op for
        ``"iid"``): each object's parts, touching neighbours and support, reference view and the
        once-per-scene granularity draws, all from (``seed``, the scene's name and seed).

        Raises:
            InputError: ``errors="consistent"`` and the scene is not a synthetic one (its
                ``meta`` lacks the generator's preset parameters and seed).
        """
        if self.errors == "consistent":
            self._scene = _SceneErrors.build(scene, self)

    def cache_key(self) -> str:
        """``simulated(boundary_prob=0.5,...,spurious_size_min=0.03)``: every hyperparameter
        (``id_order`` only when it is not the default, so earlier caches stay valid)."""
        params = {k: getattr(self, k) for k in self._PARAMS}
        if self.id_order != "descending":
            params["id_order"] = self.id_order
        return format_cache_key(self.name, params)

    def __call__(self, frame: Frame) -> Masks2D:
        """Simulated masks of ``frame`` at its colour size; see ``segment_with_truth``."""
        return self.segment_with_truth(frame).masks

    # ------------------------------------------------------------------ helpers

    def _prob(self, p: float) -> float:
        return min(1.0, p * self.noise)

    def _generators(self, index: int) -> dict[str, torch.Generator]:
        gens = {}
        for stream, name in enumerate(_STREAMS):
            state = np.random.SeedSequence([self.seed, index % 2**64, stream]).generate_state(2)
            gen = torch.Generator()
            gen.manual_seed(int(state[0]) | (int(state[1] & 0x7FFFFFFF) << 32))
            gens[name] = gen
        return gens

    # ------------------------------------------------------------------ main

    def segment_with_truth(self, frame: Frame) -> SimulatedMasks:
        """Simulates the masks of one frame and reports what each mask came from.

        Args:
            frame: a synthetic frame with ``instance_ids`` (h, w) int (``label*1000+instance``,
                0 = none) on the depth grid; ``rgb`` (H, W, 3) fixes the output size (the
                instance image is resized with nearest-neighbour when the sizes differ).

        Returns:
            ``SimulatedMasks`` with ``Masks2D`` of size (H, W), M masks ordered by descending
            score (ascending with ``id_order="ascending"``), and per-mask (M,) provenance.

        Raises:
            InputError: when the frame has no ``instance_ids``.
        """
        if not isinstance(frame, Frame):
            raise InputError(f"SimulatedSegmenter expects a Frame; got {type(frame).__name__}")
        if frame.instance_ids is None:
            raise InputError(
                f"frame {frame.index}: the simulated segmenter needs synthetic frames with "
                "instance images (frame.instance_ids); got a frame without instance_ids"
            )
        out = (
            self._segment_consistent(frame)
            if self.errors == "consistent"
            else self._segment_iid(frame)
        )
        return out if self.id_order == "descending" else _ascending_ids(out)

    def _segment_iid(self, frame: Frame) -> SimulatedMasks:
        gens = self._generators(frame.index)
        native = frame.instance_ids.to(torch.int64)  # (h, w)
        height, width = frame.color_size
        ids_img = native  # (H, W): the depth-grid instance image on the colour grid
        if tuple(native.shape) != (height, width):
            ids_img = resample_labels(native, (height, width), frame.K, frame.color_K)
        device = ids_img.device
        image_area = height * width

        # Visible ground-truth instances at colour resolution.
        inst_ids, inverse = torch.unique(ids_img, return_inverse=True)  # (I0,), (H, W)
        areas = torch.bincount(inverse.flatten(), minlength=inst_ids.numel())
        real = inst_ids > 0
        inst_ids, areas = inst_ids[real], areas[real]
        rank = torch.cumsum(real.to(torch.int64), 0) - 1  # unique index → instance index
        inst_index = torch.where(real[inverse], rank[inverse], -1)  # (H, W), -1 = nothing
        num_inst = int(inst_ids.numel())

        def draw(stream: str, *size: int) -> Tensor:
            return torch.rand(size, generator=gens[stream]).to(device)

        base_scores = 1.0 - self.noise * (1.0 - self.score_min) * draw("score", num_inst)
        base_scores = base_scores.clamp(0.0, 1.0)
        keep = areas >= self.min_area
        small = areas < self.small_frac * image_area
        keep &= ~(small & (draw("miss", num_inst) < self._prob(self.miss_small_prob)))

        # Under-segmentation: each instance joins at most one merge with a touching neighbour.
        partner = torch.full((num_inst,), -1, dtype=torch.int64)
        pairs = _touching_pairs(native, frame.depth, self.merge_depth_tolerance)  # (P, 2) GT ids
        merge_gen = gens["merge"]
        if pairs.numel() and num_inst:
            pairs = pairs.to(device)
            pos = torch.searchsorted(inst_ids, pairs).clamp(max=num_inst - 1)
            found = (inst_ids[pos] == pairs).all(1)
            pairs = pos[found]  # (P', 2) instance indices
            pairs = pairs[(keep[pairs[:, 0]] & keep[pairs[:, 1]])].cpu()
            order = torch.randperm(pairs.shape[0], generator=merge_gen)
            coins = torch.rand(pairs.shape[0], generator=merge_gen) < self._prob(self.under_prob)
            for a, b in pairs[order[coins[order]]].tolist():
                if partner[a] < 0 and partner[b] < 0:
                    partner[a], partner[b] = b, a
        partner = partner.to(device)

        # One mask per kept instance, or per merged pair (owned by the larger instance).
        masks, scores, source, merged, mask_areas = [], [], [], [], []
        inst_masks = inst_index.unsqueeze(0) == torch.arange(num_inst, device=device).view(-1, 1, 1)
        merge_drop = self.noise * self.merge_score_drop * draw("merge", num_inst)
        for i in torch.nonzero(keep).flatten().tolist():
            j = int(partner[i])
            if j >= 0 and (int(areas[j]), -j) > (int(areas[i]), -i):
                continue  # the larger instance of the pair emits the merged mask
            mask, score = inst_masks[i], base_scores[i]
            if j >= 0:
                mask = mask | inst_masks[j]
                score = torch.maximum(score, base_scores[j]) - merge_drop[i]
            masks.append(mask)
            scores.append(score)
            source.append(int(inst_ids[i]))
            merged.append(int(inst_ids[j]) if j >= 0 else 0)
            mask_areas.append(int(areas[i]) + (int(areas[j]) if j >= 0 else 0))
        stack = (
            torch.stack(masks)
            if masks
            else torch.zeros(0, height, width, dtype=torch.bool, device=device)
        )  # (T, H, W)
        score_t = torch.stack(scores) if scores else torch.zeros(0, device=device)  # (T,)
        source_t = torch.tensor(source, dtype=torch.int64, device=device)
        merged_t = torch.tensor(merged, dtype=torch.int64, device=device)

        stack, score_t, source_t, merged_t, split_t = self._split(
            stack, score_t, source_t, merged_t, mask_areas, gens["split"], image_area
        )
        stack, score_t, boundary_t = self._change_boundaries(stack, score_t, gens["boundary"])

        spur_masks, spur_scores = self._spurious(height, width, device, gens["spurious"])
        num_spur = spur_masks.shape[0]
        stack = torch.cat([stack, spur_masks])  # (M0, H, W)
        score_t = torch.cat([score_t.clamp(0.0, 1.0), spur_scores]).to(torch.float32)
        zeros = torch.zeros(num_spur, dtype=torch.int64, device=device)
        source_t = torch.cat([source_t, zeros])
        merged_t = torch.cat([merged_t, zeros])
        boundary_t = torch.cat([boundary_t, zeros])
        split_t = torch.cat([split_t, zeros.bool()])

        # Order by descending score (stable: ties keep ground-truth id order), paint, drop tiny.
        order = torch.sort(score_t, descending=True, stable=True).indices
        painted = Masks2D.from_binary(stack[order], score_t[order])
        count = torch.bincount(painted.labels.flatten().long(), minlength=order.numel() + 1)[1:]
        kept = torch.nonzero(count >= self.min_area).flatten()  # (M,) positions in `order`
        lut = torch.zeros(order.numel() + 1, dtype=torch.int32, device=device)
        lut[kept + 1] = torch.arange(1, kept.numel() + 1, dtype=torch.int32, device=device)
        labels = lut[painted.labels.long()]
        final = order[kept]
        return SimulatedMasks(
            masks=Masks2D(labels=labels, scores=score_t[final].contiguous()),
            source_ids=source_t[final],
            merged_ids=merged_t[final],
            split=split_t[final],
            boundary_px=boundary_t[final],
        )

    # ------------------------------------------------------------------ consistent errors

    def _segment_consistent(self, frame: Frame) -> SimulatedMasks:
        """``segment_with_truth`` under ``errors="consistent"``: granularity and misses read
        from the prepared scene's smooth view fields, boundaries and spurious masks per frame,
        scores from each mask's IoU with its best-matching object."""
        model = self._scene
        if model is None:
            raise InputError(
                "SimulatedSegmenter(errors='consistent') needs the scene first: call "
                "prepare(scene) before segmenting its frames"
            )
        gens = self._generators(frame.index)
        native = frame.instance_ids.to(torch.int64)  # (h, w)
        height, width = frame.color_size
        ids_img = native  # (H, W)
        if tuple(native.shape) != (height, width):
            ids_img = resample_labels(native, (height, width), frame.K, frame.color_K)
        device = ids_img.device
        image_area = height * width
        inst_ids, inverse = torch.unique(ids_img.cpu(), return_inverse=True)  # (I0,), (H, W)
        areas = torch.bincount(inverse.flatten(), minlength=inst_ids.numel())
        real = inst_ids > 0
        inst_ids, areas = inst_ids[real], areas[real]
        rank = torch.cumsum(real.to(torch.int64), 0) - 1
        inst_index = torch.where(real[inverse], rank[inverse], -1)  # (H, W), -1 = nothing
        num_inst = int(inst_ids.numel())
        gt = inst_ids.tolist()

        view = model.view(frame, inst_index, areas, gt)  # per-instance view features
        frac = areas.double() / image_area  # (I,)
        p_miss = self.miss_max / (1.0 + (frac / self.miss_half_frac) ** self.miss_slope)
        p_miss = (p_miss * self.noise).clamp(max=1.0)
        u_miss = torch.tensor([model.view_field("miss", (g,), view.x[i]) for i, g in enumerate(gt)])
        keep = (areas >= self.min_area) & ~(u_miss < p_miss)
        p_flip = self._flip_prob(view)  # (I,)

        # Merges: the active contact edges of this view, joined into components.
        index_of = {g: i for i, g in enumerate(gt)}
        parent = list(range(num_inst))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for edge in model.edges:
            a, b = index_of.get(edge.a), index_of.get(edge.b)
            if a is None or b is None or not (keep[a] and keep[b]):
                continue
            k = index_of[edge.absorbed]
            base = edge.base_u < self._prob(edge.rate)
            flip = model.view_field("merge", (edge.a, edge.b), view.x[k]) < float(p_flip[k])
            if base != flip:
                parent[root(a)] = root(b)
        groups: dict[int, list[int]] = {}
        for i in torch.nonzero(keep).flatten().tolist():
            groups.setdefault(root(i), []).append(i)

        inst_masks = inst_index.unsqueeze(0) == torch.arange(num_inst).view(-1, 1, 1)  # (I, H, W)
        masks, source, merged, split = [], [], [], []
        for members in groups.values():
            members.sort(key=lambda i: (-int(areas[i]), i))
            i = members[0]
            if len(members) > 1:
                masks.append(inst_masks[members].any(0))
                source.append(gt[i])
                merged.append(gt[members[1]])
                split.append(False)
                continue
            obj = model.objects.get(gt[i])
            pieces = None
            if obj is not None and obj.splittable and areas[i] >= self.over_min_frac * image_area:
                base = obj.split_u < self._prob(self.split_prob)
                flip = model.view_field("split", (gt[i],), view.x[i]) < float(p_flip[i])
                if base != flip:
                    pieces = model.pieces(obj, view, inst_masks[i])  # (H, W) piece, -1 = other
            if pieces is None:
                masks.append(inst_masks[i])
                source.append(gt[i])
                merged.append(0)
                split.append(False)
                continue
            labels = torch.unique(pieces[pieces >= 0]).tolist()
            for q in labels:
                masks.append(pieces == q)
                source.append(gt[i])
                merged.append(0)
                split.append(len(labels) > 1)
        stack = (
            torch.stack(masks) if masks else torch.zeros(0, height, width, dtype=torch.bool)
        )  # (T, H, W)
        num_true = stack.shape[0]
        stack, _, boundary_t = self._change_boundaries(
            stack, torch.zeros(num_true), gens["boundary"]
        )
        spur_masks, _ = self._spurious(height, width, stack.device, gens["spurious"])
        stack = torch.cat([stack, spur_masks])  # (M0, H, W)
        num_spur = spur_masks.shape[0]
        zeros = torch.zeros(num_spur, dtype=torch.int64)
        source_t = torch.cat([torch.tensor(source, dtype=torch.int64), zeros])
        merged_t = torch.cat([torch.tensor(merged, dtype=torch.int64), zeros])
        split_t = torch.cat([torch.tensor(split, dtype=torch.bool), zeros.bool()])
        boundary_t = torch.cat([boundary_t.cpu(), zeros])

        # Scores: informative but noisy readings of each mask's IoU with its best object.
        iou = _best_iou(stack, inst_index, areas)  # (M0,)
        eps = torch.randn(stack.shape[0], generator=gens["score"], dtype=torch.float64)
        shortfall = (1.0 - self.score_top) + self.score_iou_slope * (1.0 - iou)
        score_t = (1.0 - self.noise * (shortfall - self.score_sigma * eps)).clamp(0.0, 1.0)
        score_t = score_t.to(torch.float32)

        order = torch.sort(score_t, descending=True, stable=True).indices
        painted = Masks2D.from_binary(stack[order], score_t[order])
        count = torch.bincount(painted.labels.flatten().long(), minlength=order.numel() + 1)[1:]
        kept = torch.nonzero(count >= self.min_area).flatten()
        lut = torch.zeros(order.numel() + 1, dtype=torch.int32)
        lut[kept + 1] = torch.arange(1, kept.numel() + 1, dtype=torch.int32)
        labels = lut[painted.labels.long()]
        final = order[kept]
        return SimulatedMasks(
            masks=Masks2D(labels=labels.to(device), scores=score_t[final].contiguous().to(device)),
            source_ids=source_t[final].to(device),
            merged_ids=merged_t[final].to(device),
            split=split_t[final].to(device),
            boundary_px=boundary_t[final].to(device),
        )

    def _flip_prob(self, view: _ViewFeatures) -> Tensor:
        """(I,) probability that an object's granularity differs from its once-drawn state."""
        dist = (view.distance / view.ref_distance).log2().abs()
        rate = (
            self.flip_base
            + self.flip_angle * view.angle / math.pi
            + self.flip_distance * dist
            + self.flip_occlusion * (1.0 - view.visible)
        )
        return (rate.clamp(0.0, 1.0) * self.noise).clamp(max=1.0)

    def _split(
        self,
        masks: Tensor,
        scores: Tensor,
        source: Tensor,
        merged: Tensor,
        areas: list[int],
        gen: torch.Generator,
        image_area: int,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Over-segments (T, H, W) masks (pixel counts ``areas``) into parts; returns the new
        stack and per-mask fields."""
        device = masks.device
        num = masks.shape[0]
        max_parts = self.over_max_parts
        # Fixed-size draws per mask keep the stream independent of which masks split.
        coin = torch.rand(num, generator=gen)
        n_parts = torch.randint(2, max_parts + 1, (num,), generator=gen)
        use_axis = torch.rand(num, generator=gen) < 0.5
        angle = torch.rand(num, generator=gen) * math.pi
        jitter = (torch.rand(num, max_parts - 1, generator=gen) * 2 - 1) * 0.25
        drops = torch.rand(num, max_parts, generator=gen) * self.noise * self.split_score_drop
        areas = torch.tensor(areas, dtype=torch.int64).view(-1)  # (T,)
        split_now = (coin < self._prob(self.over_prob)) & (areas >= self.over_min_frac * image_area)
        split_now &= areas >= 2  # something to cut
        if not bool(split_now.any()):
            return masks, scores, source, merged, torch.zeros(num, dtype=torch.bool, device=device)
        out_m, out_s, out_src, out_mrg, out_split = [], [], [], [], []
        for t in range(num):
            if not split_now[t]:
                out_m.append(masks[t : t + 1])
                out_s.append(scores[t : t + 1])
                out_src.append(source[t : t + 1])
                out_mrg.append(merged[t : t + 1])
                out_split.append(torch.zeros(1, dtype=torch.bool, device=device))
                continue
            coords = torch.nonzero(masks[t]).to(torch.float32)  # (P, 2) row, col
            centred = coords - coords.mean(0)
            if use_axis[t]:
                cov = centred.T @ centred / coords.shape[0]  # (2, 2)
                direction = torch.linalg.eigh(cov).eigenvectors[:, -1]
            else:
                a = float(angle[t])
                direction = torch.tensor([math.sin(a), math.cos(a)], device=device)
            proj = centred @ direction  # (P,)
            k = int(n_parts[t])
            q = (torch.arange(1, k, dtype=torch.float32) + jitter[t, : k - 1]) / k
            cuts = torch.quantile(proj, q.to(device))  # (k - 1,)
            part = torch.bucketize(proj, cuts)  # (P,) in 0..k-1
            part_img = torch.full(masks.shape[1:], -1, dtype=torch.int64, device=device)
            part_img[masks[t]] = part
            parts = part_img.unsqueeze(0) == torch.arange(k, device=device).view(-1, 1, 1)
            nonempty = parts.flatten(1).any(1)
            parts = parts[nonempty]  # (k', H, W)
            kk = parts.shape[0]
            out_m.append(parts)
            out_s.append(scores[t] - drops[t, :k][nonempty.cpu()].to(device))
            out_src.append(source[t].repeat(kk))
            out_mrg.append(merged[t].repeat(kk))
            out_split.append(torch.full((kk,), kk > 1, dtype=torch.bool, device=device))
        return (
            torch.cat(out_m),
            torch.cat(out_s),
            torch.cat(out_src),
            torch.cat(out_mrg),
            torch.cat(out_split),
        )

    def _change_boundaries(
        self, masks: Tensor, scores: Tensor, gen: torch.Generator
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Erodes or dilates (T, H, W) masks in place; returns them, scores, signed px change (T,)."""
        device = masks.device
        num = masks.shape[0]
        coin = torch.rand(num, generator=gen)
        erode = torch.rand(num, generator=gen) < 0.5
        px = torch.randint(self.boundary_px_min, self.boundary_px_max + 1, (num,), generator=gen)
        drops = torch.rand(num, generator=gen) * self.noise * self.boundary_score_drop
        px = torch.clamp(torch.round(px * self.noise), min=1).to(torch.int64)
        change = torch.where(coin < self._prob(self.boundary_prob), px, 0)
        change = torch.where(erode, -change, change)  # (T,) signed
        todo = torch.nonzero(change).flatten().tolist()
        if not todo:
            return masks, scores, change.to(device)
        height, width = masks.shape[1:]
        rows_any = masks[todo].any(2).cpu()  # (T', H)
        cols_any = masks[todo].any(1).cpu()  # (T', W)
        for n, t in enumerate(todo):
            amount = abs(int(change[t]))
            rows, cols = torch.nonzero(rows_any[n]).flatten(), torch.nonzero(cols_any[n]).flatten()
            if rows.numel() == 0:
                change[t] = 0
                continue
            # Crop the bounding box plus `amount` px; the crop edge is either background or the
            # image edge, which (through -inf padding) never erodes an object cut by the image.
            r0, r1 = max(int(rows[0]) - amount, 0), min(int(rows[-1]) + amount + 1, height)
            c0, c1 = max(int(cols[0]) - amount, 0), min(int(cols[-1]) + amount + 1, width)
            crop = masks[t, r0:r1, c0:c1].to(torch.float32)[None, None]  # (1, 1, h, w)
            sign = 1.0 if change[t] > 0 else -1.0
            k = 2 * amount + 1  # square structuring element, as two separable 1-D max-pools
            y = F.max_pool2d(sign * crop, (k, 1), stride=1, padding=(amount, 0))
            y = F.max_pool2d(y, (1, k), stride=1, padding=(0, amount))
            new = (sign * y)[0, 0] > 0.5  # (h, w)
            if sign < 0 and int(new.sum()) < self.min_area:
                change[t] = 0  # erosion would all but erase the mask: leave it
                continue
            masks[t, r0:r1, c0:c1] = new
        changed = (change != 0).to(device)
        scores = scores - torch.where(changed, drops.to(device), 0.0)
        return masks, scores, change.to(device)

    def _spurious(
        self, height: int, width: int, device: torch.device, gen: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        """Random ellipses/rectangles: (S, H, W) bool and (S,) float32 scores."""
        rate = torch.tensor([self.spurious_rate * self.noise], dtype=torch.float64)
        num = int(torch.poisson(rate, generator=gen).item()) if rate.item() > 0 else 0
        if num == 0:
            return (
                torch.zeros(0, height, width, dtype=torch.bool, device=device),
                torch.zeros(0, dtype=torch.float32, device=device),
            )
        u = torch.rand(num, 7, generator=gen).to(device)
        side = min(height, width)
        size_lo, size_hi = self.spurious_size_min * side, self.spurious_size_max * side
        cy, cx = u[:, 0] * (height - 1), u[:, 1] * (width - 1)
        half_a = (size_lo + u[:, 2] * (size_hi - size_lo)).clamp(min=1.0)
        half_b = (size_lo + u[:, 3] * (size_hi - size_lo)).clamp(min=1.0)
        theta = u[:, 4] * math.pi
        is_ellipse = u[:, 5] < 0.5
        scores = self.spurious_score_min + u[:, 6] * (
            self.spurious_score_max - self.spurious_score_min
        )
        rows = torch.arange(height, device=device, dtype=torch.float32).view(1, -1, 1)
        cols = torch.arange(width, device=device, dtype=torch.float32).view(1, 1, -1)
        dy, dx = rows - cy.view(-1, 1, 1), cols - cx.view(-1, 1, 1)  # (S, H, 1), (S, 1, W)
        cos, sin = torch.cos(theta).view(-1, 1, 1), torch.sin(theta).view(-1, 1, 1)
        along = (dx * cos + dy * sin) / half_a.view(-1, 1, 1)  # (S, H, W)
        across = (-dx * sin + dy * cos) / half_b.view(-1, 1, 1)
        ellipse = along**2 + across**2 <= 1.0
        rectangle = (along.abs() <= 1.0) & (across.abs() <= 1.0)
        masks = torch.where(is_ellipse.view(-1, 1, 1), ellipse, rectangle)  # (S, H, W)
        return masks, scores.to(torch.float32)


def _touching_pairs(ids: Tensor, depth: Tensor, depth_tolerance: float) -> Tensor:
    """Unique (P, 2) int64 pairs (a < b) of instance ids that are 4-neighbours in ``ids`` (h, w)
    with both depths valid (> 0) and differing by less than ``depth_tolerance`` metres."""
    found = []
    for a, b, da, db in (
        (ids[:, :-1], ids[:, 1:], depth[:, :-1], depth[:, 1:]),
        (ids[:-1, :], ids[1:, :], depth[:-1, :], depth[1:, :]),
    ):
        ok = (
            (a > 0) & (b > 0) & (a != b) & (da > 0) & (db > 0) & ((da - db).abs() < depth_tolerance)
        )
        found.append(torch.stack([torch.minimum(a[ok], b[ok]), torch.maximum(a[ok], b[ok])], 1))
    pairs = torch.cat(found)  # (Q, 2)
    if pairs.numel() == 0:
        return pairs
    return torch.unique(pairs, dim=0)


# ---------------------------------------------------------------------- the consistent model

_FIELD_FEATURES = 64  # random Fourier features per smooth view field
_FIELD_STREAMS = {"miss": 0, "merge": 1, "split": 2}
_BOX_PAD = 0.015  # metres added round every part box, so a ray at a part's edge still hits it


class _ViewFeatures(NamedTuple):
    """How one frame sees each of its I visible instances, and its camera rays.

    Attributes:
        x: (I, 5) float64 field coordinates: view direction (3, unit, object → camera) over the
            direction scale, log distance over its scale, visible fraction over its scale.
        distance: (I,) float64 metres from the object's centre to the camera.
        ref_distance: (I,) float64 metres of the object's reference view.
        angle: (I,) float64 radians between the view direction and the reference direction.
        visible: (I,) float64 visible pixels / unoccluded silhouette pixels, in [0, 1].
        origin: (3,) float64 camera centre, world metres.
        dirs: (H, W, 3) float64 world direction of each pixel's ray (camera z = 1).
    """

    x: Tensor
    distance: Tensor
    ref_distance: Tensor
    angle: Tensor
    visible: Tensor
    origin: Tensor
    dirs: Tensor


@dataclass
class _ObjectErrors:
    """One instance's geometry and once-per-scene draws.

    Attributes:
        lo, hi: (P, 3) float64 corners of its part boxes in its local frame (padded), metres.
        yaw: rotation of the local frame about +z, radians; position: (3,) its world origin.
        pieces: (P,) int64 piece of each part (``part_pieces``); one piece = cut by planes.
        centre: (3,) float64 world centre; ref_dir: (3,) unit reference view direction;
        ref_distance: metres of the reference view.
        structure: a wall or the floor (no silhouette test: its visible fraction is 1).
        split_u: uniform draw deciding the reference granularity (split when < split_prob).
        cut_normal: (3,) local unit normal of the cutting planes of a one-piece object.
        cut_at: (k-1,) positions of the cutting planes along ``cut_normal``, metres.
        splittable: has two pieces or more, or is at least ``split_min_size`` across.
    """

    lo: Tensor
    hi: Tensor
    yaw: float
    position: Tensor
    pieces: Tensor
    centre: Tensor
    ref_dir: Tensor
    ref_distance: float
    structure: bool
    split_u: float
    cut_normal: Tensor
    cut_at: Tensor
    splittable: bool

    def to_local(self, origin: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor]:
        """World ray ``origin`` (3,) and ``dirs`` (N, 3) in the object's local frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        return (origin - self.position) @ rot, dirs @ rot  # row vectors: R^T v


@dataclass
class _Edge:
    """A contact the segmenter may merge: instances ``a`` < ``b`` (GT ids); ``absorbed`` is the
    one whose view decides (the object on top, or the smaller of two neighbours); ``rate`` the
    reference merge probability; ``base_u`` its once-per-scene uniform draw."""

    a: int
    b: int
    absorbed: int
    rate: float
    base_u: float


@dataclass
class _SceneErrors:
    """The view-consistent error model of one synthetic scene (see ``SimulatedSegmenter``)."""

    objects: dict[int, _ObjectErrors]
    edges: list[_Edge]
    seed: tuple[int, ...]
    direction_scale: float
    log_distance_scale: float
    visible_scale: float
    _fields: dict = field(default_factory=dict)

    @classmethod
    def build(cls, scene: Scene | SceneStream, seg: SimulatedSegmenter) -> _SceneErrors:
        meta = getattr(scene, "meta", None) or {}
        if meta.get("generator") != "ovmap.synthetic" or "params" not in meta:
            raise InputError(
                f"scene {getattr(scene, 'name', '?')!r}: SimulatedSegmenter(errors='consistent') "
                "needs a synthetic scene (meta with generator 'ovmap.synthetic', its preset "
                "params and seed); got one without them"
            )
        params = dict(meta["params"])
        preset = SyntheticPreset(**params)
        layout = make_synthetic_layout(preset, int(meta["seed"]))
        ids = class_ids()
        table = meta.get("objects", {})
        placed = {ids[o.spec.name] * 1000 + o.instance: o for o in layout.objects}
        listed = {int(e["gt_id"]) for e in table.values() if not e.get("structure")}
        if table and listed != set(placed):
            raise InputError(
                f"scene {scene.name!r}: its objects {sorted(listed)} differ from the layout "
                f"regenerated from its preset and seed {sorted(placed)}"
            )
        key = (seg.seed, zlib.crc32(str(scene.name).encode()), int(meta["seed"]))
        room = torch.tensor([float(x) for x in meta.get("room_size", layout.size)])
        eye = torch.tensor(
            [room[0] / 2, room[1] / 2, sum(preset.camera_height) / 2], dtype=torch.float64
        )

        def rng(*k: int) -> np.random.Generator:
            return np.random.default_rng(np.random.SeedSequence([*key, *k]))

        objects: dict[int, _ObjectErrors] = {}
        boxes: dict[int, tuple] = {}
        for gt, obj in placed.items():
            lo = torch.tensor([p.lo for p in obj.spec.parts], dtype=torch.float64)
            hi = torch.tensor([p.hi for p in obj.spec.parts], dtype=torch.float64)
            front = (math.sin(obj.yaw), -math.cos(obj.yaw))
            boxes[gt] = (lo, hi, obj.yaw, torch.tensor(obj.position, dtype=torch.float64))
            boxes[gt] += (torch.tensor(part_pieces(obj.spec)), torch.tensor(obj.aabb), front)
        for entry in table.values():
            if entry.get("structure") and entry.get("bbox") is not None:
                lo, hi = (torch.tensor(c, dtype=torch.float64) for c in entry["bbox"])
                box = torch.stack([lo, hi])
                boxes[int(entry["gt_id"])] = (
                    lo[None],
                    hi[None],
                    0.0,
                    torch.zeros(3, dtype=torch.float64),
                    torch.zeros(1, dtype=torch.int64),
                    box,
                    (0.0, -1.0),
                    True,
                )
        for gt, (lo, hi, yaw, pos, pieces, aabb, front, *structure) in boxes.items():
            draw = rng(1, gt)
            split_u = float(draw.uniform())
            centre = torch.as_tensor(aabb, dtype=torch.float64).mean(0)
            to_eye = eye - centre
            if float(to_eye.norm()) < 0.3:
                to_eye = torch.tensor([front[0], front[1], 0.5], dtype=torch.float64)
            extent = hi.max(0).values - lo.min(0).values  # (3,) local
            a, b = torch.argsort(extent, descending=True)[:2].tolist()
            phi = float(draw.uniform(0, math.pi))
            normal = torch.zeros(3, dtype=torch.float64)
            normal[a], normal[b] = math.cos(phi), math.sin(phi)
            n_cut = int(draw.integers(2, seg.over_max_parts + 1))
            jitter = draw.uniform(-0.25, 0.25, n_cut - 1)
            corners = torch.stack(
                [
                    torch.where(torch.tensor(m) == 1, hi.max(0).values, lo.min(0).values)
                    for m in np.ndindex(2, 2, 2)
                ]
            )  # (8, 3)
            proj = corners @ normal
            low, high = float(proj.min()), float(proj.max())
            cut_at = low + (np.arange(1, n_cut) + jitter) / n_cut * (high - low)
            n_pieces = int(pieces.max()) + 1
            objects[gt] = _ObjectErrors(
                lo=lo - _BOX_PAD,
                hi=hi + _BOX_PAD,
                yaw=float(yaw),
                position=pos,
                pieces=pieces,
                centre=centre,
                ref_dir=to_eye / to_eye.norm(),
                ref_distance=float(to_eye.norm().clamp(1.0, 4.0)),
                structure=bool(structure),
                split_u=split_u,
                cut_normal=normal,
                cut_at=torch.tensor(cut_at, dtype=torch.float64),
                splittable=n_pieces >= 2 or float(extent.max()) >= seg.split_min_size,
            )

        gt_of = {o.instance: g for g, o in placed.items()}
        volume = {g: float(np.prod(o.spec.size)) for g, o in placed.items()}
        edges: dict[tuple[int, int], _Edge] = {}
        for top, other, kind in layout.contacts:
            ga, gb = gt_of.get(int(top)), gt_of.get(int(other))
            if ga is None or gb is None or ga == gb:
                continue
            a, b = min(ga, gb), max(ga, gb)
            if (a, b) in edges:
                continue
            on = kind == "on"
            absorbed = ga if on or volume[ga] <= volume[gb] else gb
            rate = seg.merge_support_prob if on else seg.merge_neighbour_prob
            edges[(a, b)] = _Edge(a, b, absorbed, rate, float(rng(2, a, b).uniform()))
        return cls(
            objects=objects,
            edges=list(edges.values()),
            seed=key,
            direction_scale=2.0 * math.sin(math.radians(seg.view_scale_deg) / 2.0),
            log_distance_scale=seg.view_scale_log_distance,
            visible_scale=seg.view_scale_visible,
        )

    def view_field(self, stream: str, key: tuple[int, ...], x: Tensor) -> float:
        """A smooth random field in (0, 1) of the view ``x`` (5,), fixed per (stream, key).

        Random Fourier features of a unit-variance Gaussian field with a squared-exponential
        kernel of unit length in ``x``'s (scaled) coordinates, mapped through the normal CDF:
        uniform for one view, nearly equal for views closer than the scales, independent for
        views far apart.
        """
        name = (stream, key)
        if name not in self._fields:
            gen = np.random.default_rng(
                np.random.SeedSequence([*self.seed, 10 + _FIELD_STREAMS[stream], *key])
            )
            omega = torch.from_numpy(gen.standard_normal((_FIELD_FEATURES, 5)))
            phase = torch.from_numpy(gen.uniform(0, 2 * math.pi, _FIELD_FEATURES))
            self._fields[name] = (omega, phase)
        omega, phase = self._fields[name]
        value = math.sqrt(2.0 / _FIELD_FEATURES) * torch.cos(omega @ x + phase).sum()
        return 0.5 * (1.0 + math.erf(float(value) / math.sqrt(2.0)))

    def view(self, frame: Frame, inst_index: Tensor, areas: Tensor, gt: list[int]) -> _ViewFeatures:
        """View features of the I instances ``gt`` with pixel counts ``areas`` (I,) in
        ``inst_index`` (H, W) (-1 = none)."""
        height, width = inst_index.shape
        pose = frame.cam_to_world.to(torch.float64).cpu()
        k = frame.color_K.to(torch.float64).cpu()
        cols = (torch.arange(width, dtype=torch.float64) - k[0, 2]) / k[0, 0]
        rows = (torch.arange(height, dtype=torch.float64) - k[1, 2]) / k[1, 1]
        cam = torch.stack(
            [
                cols.expand(height, width),
                rows[:, None].expand(height, width),
                torch.ones(height, width, dtype=torch.float64),
            ],
            -1,
        )  # (H, W, 3)
        dirs = cam @ pose[:3, :3].T  # (H, W, 3) world
        origin = pose[:3, 3]
        n = len(gt)
        direction = torch.zeros(n, 3, dtype=torch.float64)
        direction[:, 2] = 1.0
        distance = torch.ones(n, dtype=torch.float64)
        ref_distance = torch.ones(n, dtype=torch.float64)
        angle = torch.zeros(n, dtype=torch.float64)
        visible = torch.ones(n, dtype=torch.float64)
        for i, g in enumerate(gt):
            obj = self.objects.get(g)
            if obj is None:
                continue
            offset = origin - obj.centre
            distance[i] = offset.norm().clamp(min=1e-3)
            direction[i] = offset / distance[i]
            ref_distance[i] = obj.ref_distance
            angle[i] = torch.arccos((direction[i] @ obj.ref_dir).clamp(-1.0, 1.0))
            if not obj.structure:
                silhouette = _silhouette_pixels(obj, pose, k, dirs)
                visible[i] = min(1.0, float(areas[i]) / max(silhouette, 1))
        x = torch.cat(
            [
                direction / self.direction_scale,
                distance.log()[:, None] / self.log_distance_scale,
                visible[:, None] / self.visible_scale,
            ],
            1,
        )  # (I, 5)
        return _ViewFeatures(x, distance, ref_distance, angle, visible, origin, dirs)

    def pieces(self, obj: _ObjectErrors, view: _ViewFeatures, mask: Tensor) -> Tensor:
        """(H, W) int64 piece of each pixel of ``mask`` (H, W) bool, -1 elsewhere: the piece
        of the part box its ray hits first, or for a one-piece object the slab between
        cutting planes its hit point lies in."""
        pixels = torch.nonzero(mask)  # (N, 2)
        origin, dirs = obj.to_local(view.origin, view.dirs[pixels[:, 0], pixels[:, 1]])
        t_near, t_far = _ray_boxes(origin, dirs, obj.lo, obj.hi)  # (N, P)
        entry = t_near.clamp(min=0.0)
        hit = t_far >= entry
        cost = torch.where(hit, entry, 1e6 + (t_near - t_far))
        part = cost.argmin(1)  # (N,)
        if int(obj.pieces.max()) >= 1:
            piece = obj.pieces[part]
        else:
            t = entry.gather(1, part[:, None])[:, 0]
            point = origin + t[:, None] * dirs  # (N, 3) local
            piece = torch.bucketize(point @ obj.cut_normal, obj.cut_at)
        out = torch.full(mask.shape, -1, dtype=torch.int64)
        out[pixels[:, 0], pixels[:, 1]] = piece
        return out


def _ray_boxes(origin: Tensor, dirs: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Slab test of rays ``origin`` (3,) + t·``dirs`` (N, 3) against boxes ``lo``/``hi`` (P, 3):
    (N, P) entry and exit t (a ray hits a box where exit >= max(entry, 0))."""
    safe = torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    inv = 1.0 / safe  # (N, 3)
    t1 = (lo[None] - origin) * inv[:, None]  # (N, P, 3)
    t2 = (hi[None] - origin) * inv[:, None]
    return torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)


def _silhouette_pixels(obj: _ObjectErrors, pose: Tensor, k: Tensor, dirs: Tensor) -> int:
    """Pixels of the image whose ray hits one of ``obj``'s part boxes, occluders ignored."""
    height, width = dirs.shape[:2]
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    pick = torch.tensor(list(np.ndindex(2, 2, 2)), dtype=torch.bool)  # (8, 3)
    corners = torch.where(pick[None], obj.hi[:, None], obj.lo[:, None]).reshape(-1, 3)
    world = corners @ rot.T + obj.position
    cam = (world - pose[:3, 3]) @ pose[:3, :3]  # (8P, 3)
    r0, r1, c0, c1 = 0, height, 0, width
    if bool((cam[:, 2] > 0.05).all()):
        uv = cam[:, :2] / cam[:, 2:] * k.diagonal()[:2] + k[:2, 2]
        c0, c1 = max(int(uv[:, 0].min()), 0), min(int(uv[:, 0].max()) + 2, width)
        r0, r1 = max(int(uv[:, 1].min()), 0), min(int(uv[:, 1].max()) + 2, height)
        if r0 >= r1 or c0 >= c1:
            return 0
    region = dirs[r0:r1, c0:c1].reshape(-1, 3)
    origin, local = obj.to_local(pose[:3, 3], region)
    t_near, t_far = _ray_boxes(origin, local, obj.lo, obj.hi)
    return int((t_far >= t_near.clamp(min=0.0)).any(1).sum())


def _best_iou(masks: Tensor, inst_index: Tensor, areas: Tensor) -> Tensor:
    """(M,) float64 IoU of each mask (M, H, W) with its best-matching instance of
    ``inst_index`` (H, W) (-1 = none; instance pixel counts ``areas`` (I,)); 0 when none."""
    out = torch.zeros(masks.shape[0], dtype=torch.float64)
    areas = areas.to(torch.float64)
    for t in range(masks.shape[0]):
        idx = inst_index[masks[t]]
        idx = idx[idx >= 0]
        if idx.numel() == 0:
            continue
        inter = torch.bincount(idx, minlength=areas.numel()).to(torch.float64)
        union = float(masks[t].sum()) + areas - inter
        out[t] = (inter / union).max()
    return out
