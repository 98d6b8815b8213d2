"""Switchable depth-sensor artefacts (holes, noise, range, dropouts) applied to clean rendered depth."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ovmap.data.types import check_tensor
from ovmap.errors import InputError
from ovmap.utils.params import Fraction, Metres, NonNegative, Positive, Range, check_fields

_FLAGS = ("reflective_holes", "depth_noise", "max_range", "grazing_dropout", "boundary_dropout")


@dataclass(frozen=True)
class SensorArtefacts:
    """Which depth-sensor artefacts to apply, with their parameters (a Kinect/Structure-like sensor).

    Attributes:
        reflective_holes: no depth on glass, mirrors and screens (the colour camera still sees them).
        reflective_hole_prob: probability a reflective pixel loses its depth.
        depth_noise: Gaussian noise whose σ grows with the square of the distance.
        noise_sigma_1m: σ in metres at 1 m (σ(z) = ``noise_sigma_1m`` · z², z in metres).
        max_range: no depth beyond ``max_depth``.
        max_depth: metres.
        grazing_dropout: pixels whose ray meets the surface at a grazing angle may lose depth.
        grazing_cos: |cos(ray, normal)| below which a pixel counts as grazing.
        grazing_prob: probability a grazing pixel loses its depth.
        boundary_dropout: a band around depth discontinuities and instance edges may lose depth.
        boundary_width: width of the band in pixels (1..3); the k-th pixel ring from the edge drops
            with ``boundary_prob · (width - k + 1) / width``.
        boundary_prob: drop probability right at the edge.
        boundary_jump: relative depth step |Δz| / z between neighbours that counts as a
            discontinuity.
    """

    reflective_holes: bool = True
    reflective_hole_prob: Fraction = 1.0
    depth_noise: bool = True
    noise_sigma_1m: NonNegative = 0.0015
    max_range: bool = True
    max_depth: Metres = 4.0
    grazing_dropout: bool = True
    grazing_cos: Fraction = 0.2
    grazing_prob: Fraction = 0.7
    boundary_dropout: bool = True
    boundary_width: Annotated[int, Range(ge=1, le=3)] = 2
    boundary_prob: Fraction = 0.5
    boundary_jump: Positive = 0.05

    def __post_init__(self) -> None:
        for name in _FLAGS:
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise InputError(
                    f"SensorArtefacts.{name} must be a bool; got {getattr(self, name)!r}"
                )
        check_fields(self, "dataset.artefacts")

    @classmethod
    def none(cls) -> SensorArtefacts:
        """Every artefact off: the depth is the clean rendered z-depth."""
        return cls(**{name: False for name in _FLAGS})

    @classmethod
    def from_dict(cls, values: Mapping[str, object] | None) -> SensorArtefacts:
        """Builds from a (Hydra) mapping of field names; missing fields keep their defaults.

        Raises:
            InputError: a key that is not a field (the message lists the valid ones).
        """
        values = dict(values or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(
                f"unknown sensor artefact(s) {unknown}; valid: {', '.join(sorted(names))}"
            )
        return cls(**values)

    @property
    def any_enabled(self) -> bool:
        """Whether at least one artefact is switched on."""
        return any(getattr(self, name) for name in _FLAGS)


def frame_generator(seed: int, frame: int, stream: int) -> torch.Generator:
    """A torch generator seeded by (scene ``seed``, ``frame`` index, random ``stream``)."""
    state = np.random.SeedSequence([seed, frame, stream]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state) & 0x7FFF_FFFF_FFFF_FFFF)


def _dilate(mask: Tensor) -> Tensor:
    """(H, W) bool grown by one pixel in the 8-neighbourhood."""
    out = mask.clone()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    rows = out.clone()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


def edge_mask(depth: Tensor, instance_ids: Tensor, jump: float) -> Tensor:
    """(H, W) bool: pixels whose 4-neighbour is another instance or a relative depth step > ``jump``.

    Args:
        depth: (H, W) float32 metres, 0 = nothing hit.
        instance_ids: (H, W) int64 instance id per pixel.
        jump: relative depth step |Δz| / max(z) that counts as a discontinuity.

    Example:
        >>> d = torch.ones(3, 4); d[:, 2:] = 2.0
        >>> edge_mask(d, torch.zeros(3, 4, dtype=torch.int64), 0.1)[0].tolist()
        [False, True, True, False]
    """
    edge = torch.zeros_like(depth, dtype=torch.bool)
    for dim in (0, 1):
        a, b = (
            depth.narrow(dim, 0, depth.shape[dim] - 1),
            depth.narrow(dim, 1, depth.shape[dim] - 1),
        )
        ia = instance_ids.narrow(dim, 0, depth.shape[dim] - 1)
        ib = instance_ids.narrow(dim, 1, depth.shape[dim] - 1)
        step = (a - b).abs() > jump * torch.maximum(a, b)
        cut = (step | (ia != ib)) & (a > 0) & (b > 0)  # (H-1, W) or (H, W-1)
        pad_lo = [0, 0, 0, 1] if dim == 0 else [0, 1, 0, 0]
        pad_hi = [0, 0, 1, 0] if dim == 0 else [1, 0, 0, 0]
        edge |= F.pad(cut, pad_lo) | F.pad(cut, pad_hi)
    return edge


def apply_sensor_artefacts(
    depth: Tensor,
    reflective: Tensor,
    cos_incidence: Tensor,
    instance_ids: Tensor,
    artefacts: SensorArtefacts,
    seed: int,
    frame: int,
) -> Tensor:
    """Turns a clean z-depth image into what a structured-light depth sensor would return.

    Each artefact draws from its own generator seeded by (``seed``, ``frame``, artefact), so a
    frame is identical whenever it is rendered and switching one artefact leaves the others
    unchanged.

    Args:
        depth: (H, W) float32 clean z-depth, metres, 0 = nothing hit.
        reflective: (H, W) bool, pixels showing glass, mirror or screen.
        cos_incidence: (H, W) float32 |cos| of the angle between the ray and the surface normal.
        instance_ids: (H, W) int64 GT id per pixel (edges between instances drop out).
        artefacts: which artefacts to apply.
        seed: scene seed.
        frame: frame index.

    Returns:
        (H, W) float32 depth in metres, 0 = invalid.

    Example:
        >>> d = torch.full((4, 5), 5.0); none = torch.zeros(4, 5, dtype=torch.bool)
        >>> out = apply_sensor_artefacts(d, none, torch.ones(4, 5), torch.zeros(4, 5, dtype=torch.int64),
        ...                              SensorArtefacts(), seed=0, frame=0)
        >>> float(out.max())
        0.0
    """
    check_tensor("depth", depth, (None, None), (torch.float32,))
    hw = tuple(depth.shape)
    check_tensor("reflective", reflective, hw, (torch.bool,))
    check_tensor("cos_incidence", cos_incidence, hw, (torch.float32,))
    check_tensor("instance_ids", instance_ids, hw, (torch.int64,))
    out = depth.clone()
    drop = torch.zeros_like(reflective)
    a = artefacts
    if a.reflective_holes:
        g = frame_generator(seed, frame, 0)
        drop |= reflective & (torch.rand(hw, generator=g) < a.reflective_hole_prob)
    if a.grazing_dropout:
        g = frame_generator(seed, frame, 1)
        drop |= (cos_incidence < a.grazing_cos) & (torch.rand(hw, generator=g) < a.grazing_prob)
    if a.boundary_dropout:
        g = frame_generator(seed, frame, 2)
        ring = edge_mask(depth, instance_ids, a.boundary_jump)
        band = torch.zeros(hw, dtype=torch.float32)
        width = int(a.boundary_width)
        for k in range(1, width + 1):  # ring k (1 = the edge pixels) gets a falling probability
            band = torch.where(ring & (band == 0), a.boundary_prob * (width - k + 1) / width, band)
            ring = _dilate(ring)
        drop |= torch.rand(hw, generator=g) < band
    if a.depth_noise:
        g = frame_generator(seed, frame, 3)
        out = out + a.noise_sigma_1m * out * out * torch.randn(hw, generator=g)
    if a.max_range:
        drop |= out > a.max_depth
    out = torch.where(drop | (depth <= 0) | (out <= 0), torch.zeros_like(out), out)
    return out
