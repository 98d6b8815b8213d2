"""Colour conversions the palettes share."""

from __future__ import annotations

import torch
from torch import Tensor


def hsv_to_rgb(h: Tensor, s: Tensor, v: Tensor) -> Tensor:
    """(K, 3) float RGB in [0, 1] of K colours given as hue, saturation and value in [0, 1].

    Example:
        >>> hsv_to_rgb(torch.tensor([0.0, 1 / 3]), torch.ones(2), torch.ones(2)).tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    """
    i = torch.floor(h * 6) % 6
    f = h * 6 - torch.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = torch.stack(
        [
            torch.stack([v, t, p], -1),
            torch.stack([q, v, p], -1),
            torch.stack([p, v, t], -1),
            torch.stack([p, q, v], -1),
            torch.stack([t, p, v], -1),
            torch.stack([v, p, q], -1),
        ],
        0,
    )  # (6, K, 3)
    return table[i.long(), torch.arange(h.shape[0])]
