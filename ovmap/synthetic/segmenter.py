"""CropFormer-like class-agnostic 2D masks simulated from synthetic ground-truth instance images."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.ops.image import resample_labels
from ovmap.segment2d.base import Segmenter, format_cache_key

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


class SimulatedSegmenter(Segmenter):
    """Turns a synthetic frame's ground-truth instance image into CropFormer-like noisy masks.

    Corruptions, applied in this order to the instances visible in the frame:

    1. missed small objects: instances under ``small_frac`` × H·W pixels dropped with
       ``miss_small_prob``;
    2. under-segmentation: pairs of instances that touch in the image (4-neighbour pixel pairs
       whose valid depths differ by < ``merge_depth_tol`` m) merged with ``under_prob``; each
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

    ``noise`` multiplies every probability, the spurious rate, the score spreads and drops, and
    the boundary pixel amounts (rounded, at least 1 px when a change happens); ``noise=0``
    gives exactly one mask per visible instance of at least ``min_area`` pixels, equal to its
    pixels, with score 1.0. Randomness comes from generators seeded by (``seed``,
    ``frame.index``), so a frame gives the same masks whenever and in whatever order it is
    segmented.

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
        merge_depth_tol: metres; touching pixels must differ by less in depth.
        merge_score_drop: largest score drop of a merged mask.
        boundary_prob: probability of eroding or dilating a mask.
        boundary_px_min: smallest boundary change in pixels (at noise 1).
        boundary_px_max: largest boundary change in pixels (at noise 1).
        boundary_score_drop: largest score drop of a mask with a changed boundary.
        miss_small_prob: probability that a small instance is missed.
        small_frac: instances under this fraction of H·W pixels count as small.
        spurious_rate: mean number of spurious masks per frame (at noise 1).
        spurious_score_min: lowest spurious score.
        spurious_score_max: highest spurious score.
        spurious_size_min: smallest spurious half-size as a fraction of min(H, W).
        spurious_size_max: largest spurious half-size as a fraction of min(H, W).

    Example:
        >>> ids = torch.zeros(8, 8, dtype=torch.int64); ids[1:4, 1:4] = 3001; ids[5:8, 2:7] = 5001
        >>> frame = Frame(rgb=torch.zeros(8, 8, 3, dtype=torch.uint8), depth=torch.ones(8, 8),
        ...               K=torch.eye(3), cam_to_world=torch.eye(4), index=0, instance_ids=ids)
        >>> masks = SimulatedSegmenter(noise=0.0, min_area=4)(frame)
        >>> masks.scores.tolist(), int(masks.labels.max())
        ([1.0, 1.0], 2)
    """

    name = "simulated"

    def __init__(
        self,
        noise: float = 1.0,
        seed: int = 0,
        min_area: int = 10,
        score_min: float = 0.75,
        over_prob: float = 0.1,
        over_max_parts: int = 3,
        over_min_frac: float = 0.01,
        split_score_drop: float = 0.15,
        under_prob: float = 0.15,
        merge_depth_tol: float = 0.05,
        merge_score_drop: float = 0.15,
        boundary_prob: float = 0.5,
        boundary_px_min: int = 1,
        boundary_px_max: int = 3,
        boundary_score_drop: float = 0.05,
        miss_small_prob: float = 0.5,
        small_frac: float = 0.003,
        spurious_rate: float = 1.0,
        spurious_score_min: float = 0.3,
        spurious_score_max: float = 0.8,
        spurious_size_min: float = 0.03,
        spurious_size_max: float = 0.15,
    ):
        where = "SimulatedSegmenter"
        for key, value in {
            "noise": noise,
            "merge_depth_tol": merge_depth_tol,
            "spurious_rate": spurious_rate,
            "over_min_frac": over_min_frac,
            "small_frac": small_frac,
        }.items():
            if not float(value) >= 0:
                raise InputError(f"{where}: {key} must be >= 0; got {value}")
        unit = {
            "score_min": score_min,
            "over_prob": over_prob,
            "split_score_drop": split_score_drop,
            "under_prob": under_prob,
            "merge_score_drop": merge_score_drop,
            "boundary_prob": boundary_prob,
            "boundary_score_drop": boundary_score_drop,
            "miss_small_prob": miss_small_prob,
            "spurious_score_min": spurious_score_min,
            "spurious_score_max": spurious_score_max,
            "spurious_size_min": spurious_size_min,
            "spurious_size_max": spurious_size_max,
        }
        for key, value in unit.items():
            if not 0.0 <= float(value) <= 1.0:
                raise InputError(f"{where}: {key} must be in [0, 1]; got {value}")
        if int(seed) < 0 or int(min_area) < 1 or int(over_max_parts) < 2:
            raise InputError(
                f"{where}: expected seed >= 0, min_area >= 1, over_max_parts >= 2; "
                f"got seed={seed}, min_area={min_area}, over_max_parts={over_max_parts}"
            )
        if not 1 <= int(boundary_px_min) <= int(boundary_px_max):
            raise InputError(
                f"{where}: expected 1 <= boundary_px_min <= boundary_px_max; "
                f"got {boundary_px_min} and {boundary_px_max}"
            )
        for low, high in (
            ("spurious_score_min", "spurious_score_max"),
            ("spurious_size_min", "spurious_size_max"),
        ):
            if unit[low] > unit[high]:
                raise InputError(
                    f"{where}: {low} must be <= {high}; got {unit[low]} > {unit[high]}"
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
        self.merge_depth_tol = float(merge_depth_tol)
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
        "merge_depth_tol",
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
    )

    def cache_key(self) -> str:
        """``simulated(boundary_prob=0.5,...,spurious_size_min=0.03)``: every hyperparameter."""
        return format_cache_key(self.name, {k: getattr(self, k) for k in self._PARAMS})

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
            score, and per-mask (M,) provenance.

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
        pairs = _touching_pairs(native, frame.depth, self.merge_depth_tol)  # (P, 2) GT ids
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


def _touching_pairs(ids: Tensor, depth: Tensor, depth_tol: float) -> Tensor:
    """Unique (P, 2) int64 pairs (a < b) of instance ids that are 4-neighbours in ``ids`` (h, w)
    with both depths valid (> 0) and differing by less than ``depth_tol`` metres."""
    found = []
    for a, b, da, db in (
        (ids[:, :-1], ids[:, 1:], depth[:, :-1], depth[:, 1:]),
        (ids[:-1, :], ids[1:, :], depth[:-1, :], depth[1:, :]),
    ):
        ok = (a > 0) & (b > 0) & (a != b) & (da > 0) & (db > 0) & ((da - db).abs() < depth_tol)
        found.append(torch.stack([torch.minimum(a[ok], b[ok]), torch.maximum(a[ok], b[ok])], 1))
    pairs = torch.cat(found)  # (Q, 2)
    if pairs.numel() == 0:
        return pairs
    return torch.unique(pairs, dim=0)
