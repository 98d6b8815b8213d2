"""SAM re-masking of an instance's visible pixels from random point prompts (OpenMask3D's run_sam).

The released extractor (OpenMask3D's, used by OV-MAP's code) refines each chosen view: SAM is
prompted ``rounds`` times with ``points`` pixels drawn at random from the instance's visible
pixels in that view, one mask per round (``multimask_output=False``), and the mask with the
highest SAM score is kept; its box is then cropped. ``PointPromptMasker`` does that with any
object with segment-anything's ``SamPredictor`` interface (``set_image``, ``predict``), so tests
inject a fake or a tiny random-weight model. ``load_point_masker`` builds one from a local SAM
checkpoint (``ovmap.segment2d.sam.load_sam_model``); nothing is downloaded.

Where ours differs from the release, and why:

- Each view's draws come from ``numpy.random.default_rng([seed, frame, instance])``, so a run
  is reproducible and a view's mask does not depend on which other views were masked before it
  (the release shuffles numpy's unseeded global generator). The draw itself is the release's:
  each round shuffles the (cumulatively shuffled) prompt list in place and takes its first
  ``points`` entries.
- Rounds whose mask is empty are skipped, and the best of the others is kept whatever its score
  (strictly higher wins, so the earlier round on ties). The release starts from score 0 and an
  empty ``(H, W, 3)`` array and so crashes in ``mask2box`` when no round scores above 0 or the
  winner is empty; here the caller gets None and falls back to the visible pixels' box.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.utils.extras import require


class PointPromptMasker:
    """One SAM mask per (view, instance) from random point prompts; the image is embedded once
    per frame for all of that frame's instances.

    Args:
        predictor: a segment-anything ``SamPredictor`` (or any object with its ``set_image`` /
            ``predict`` interface).
        rounds: random prompt sets per view (OpenMask3D: 10).
        points: prompt pixels per round (OpenMask3D: 5); fewer when the view has fewer pixels.
        seed: base seed of the per-view draws.
    """

    def __init__(self, predictor, rounds: int = 10, points: int = 5, seed: int = 0):
        if rounds < 1 or points < 1 or seed < 0:
            raise InputError(
                f"SAM rounds and points must be >= 1 and seed >= 0; got {rounds}, {points}, {seed}"
            )
        self.predictor = predictor
        self.rounds = int(rounds)
        self.points = int(points)
        self.seed = int(seed)

    @torch.no_grad()
    def __call__(
        self, rgb: Tensor, prompts: Sequence[Tensor], keys: Sequence[tuple[int, int]]
    ) -> list[Tensor | None]:
        """SAM's best mask for each prompt set in one colour image.

        Args:
            rgb: (Hc, Wc, 3) uint8 colour image.
            prompts: per view, (P, 2) float64 candidate prompt pixels ``(x, y)`` on ``rgb``'s
                grid (x = column), in a fixed order (the draws index into it).
            keys: per view, ``(frame, instance)``: seeds its draws.

        Returns:
            Per view, the (Hc, Wc) bool CPU mask of the best round, or None (no prompts, or
            every round gave an empty mask).
        """
        if len(prompts) != len(keys):
            raise InputError(f"got {len(prompts)} prompt sets for {len(keys)} keys")
        if not prompts:
            return []
        self.predictor.set_image(np.ascontiguousarray(rgb.cpu().numpy()))
        return [self._best(p.cpu().numpy(), key) for p, key in zip(prompts, keys)]

    def _best(self, coords: np.ndarray, key: tuple[int, int]) -> Tensor | None:
        if len(coords) == 0:
            return None
        rng = np.random.default_rng([self.seed, int(key[0]), int(key[1])])
        order = np.arange(len(coords))
        best, best_score = None, -np.inf
        for _ in range(self.rounds):
            rng.shuffle(order)
            chosen = coords[order[: self.points]]  # (p, 2)
            masks, scores, _ = self.predictor.predict(
                point_coords=chosen,
                point_labels=np.ones(len(chosen), dtype=np.int64),
                multimask_output=False,
            )
            mask, score = np.asarray(masks[0], dtype=bool), float(scores[0])
            if mask.any() and score > best_score:
                best, best_score = mask, score
        return None if best is None else torch.from_numpy(best.copy())


def load_point_masker(
    checkpoint: str | None = None,
    model_type: str = "vit_h",
    rounds: int = 10,
    points: int = 5,
    seed: int = 0,
    device: str = "cpu",
    random_weights: bool = False,
) -> PointPromptMasker | None:
    """A ``PointPromptMasker`` on a local SAM checkpoint; None when no checkpoint is given
    (the embed stage then crops the visible pixels' box).

    Args:
        checkpoint: local SAM weights (OpenMask3D: ``sam_vit_h_4b8939.pth``); None = no SAM.
        model_type: ``vit_h`` (OpenMask3D), ``vit_l`` or ``vit_b``.
        rounds, points, seed: as ``PointPromptMasker``.
        device: where SAM runs (``cpu``, ``cuda``, ``cuda:<i>``, ``auto``).
        random_weights: a random-weight model without a checkpoint (tests only).

    Raises:
        InputError: unknown model type, or a checkpoint path that is not a file.
    """
    from ovmap.segment2d.sam import check_sam_args, load_sam_model

    check_sam_args(model_type, checkpoint, random_weights or checkpoint is None, "embed.sam")
    PointPromptMasker(None, rounds, points, seed)  # bad counts fail before the model loads
    if checkpoint is None and not random_weights:
        return None
    SamPredictor = require("segment_anything", "SAM re-masking (embed.remask)").SamPredictor
    sam = load_sam_model(model_type, checkpoint, device)
    return PointPromptMasker(SamPredictor(sam), rounds=rounds, points=points, seed=seed)
