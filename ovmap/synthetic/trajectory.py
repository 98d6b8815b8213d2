"""Handheld-like camera loops through a room's free space, and ScanNet-like intrinsics."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ovmap.synthetic.layout import FLOOR, WALL, Layout

TALL = 1.2
"""Metres: the camera walks round furniture taller than this and passes over lower furniture."""
SCANNET_FOCAL = 577.87
"""ScanNet depth focal length in pixels at 640×480."""


def scannet_intrinsics(height: int, width: int) -> Tensor:
    """(3, 3) float32 ScanNet-like depth intrinsics scaled to an (H, W) image.

    Pixel centres are at integer coordinates, so the principal point scales as
    ``(c + 0.5) * scale - 0.5``.

    Example:
        >>> scannet_intrinsics(480, 640)[0].tolist()
        [577.8699951171875, 0.0, 319.5]
    """
    sx, sy = width / 640.0, height / 480.0
    return torch.tensor(
        [
            [SCANNET_FOCAL * sx, 0.0, 320.0 * sx - 0.5],
            [0.0, SCANNET_FOCAL * sy, 240.0 * sy - 0.5],
            [0.0, 0.0, 1.0],
        ],
        dtype=torch.float32,
    )


def look_pose(
    position: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray
) -> np.ndarray:
    """(T, 4, 4) camera-to-world poses in OpenCV axes (x right, y down, z forward).

    Args:
        position: (T, 3) camera centres, metres.
        yaw: (T,) heading of the optical axis about +z from +x, radians.
        pitch: (T,) angle of the optical axis below the horizon, radians.
        roll: (T,) rotation about the optical axis, radians.
    """
    cp, sp = np.cos(pitch), np.sin(pitch)
    forward = np.stack([cp * np.cos(yaw), cp * np.sin(yaw), -sp], -1)  # (T, 3)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # forward × up
    down = np.cross(forward, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = cr * right + sr * down, -sr * right + cr * down
    pose = np.tile(np.eye(4), (len(yaw), 1, 1))
    pose[:, :3, 0], pose[:, :3, 1], pose[:, :3, 2] = right, down, forward
    pose[:, :3, 3] = position
    return pose


def _obstacles(layout: Layout) -> np.ndarray:
    """(O, 2, 3) boxes of objects standing on the floor or hanging on walls."""
    boxes = [o.aabb for o in layout.objects if o.support in (FLOOR, WALL)]
    return np.array(boxes).reshape(-1, 2, 3)


def _free_radius(
    centre: np.ndarray,
    offset: np.ndarray,
    boxes: np.ndarray,
    size: np.ndarray,
    margin: float,
    wall_margin: float,
) -> np.ndarray:
    """(T,) radius factors m putting the camera ``centre + m · offset`` in free space, near 1.

    A position is free when it is ``wall_margin`` from the walls and ``margin`` from every
    obstacle taller than ``TALL`` (the camera passes over lower furniture). The factors minimise, by dynamic
    programming over the closed loop, the distance from the planned loop plus a squared-step
    penalty, so the path bends gradually round furniture instead of jumping across it.
    """
    grid = np.linspace(0.15, 1.8, 34)  # (M,) candidate factors
    pts = centre + grid[None, :, None] * offset[:, None]  # (T, M, 2)
    boxes = boxes[boxes[:, 1, 2] > TALL]
    lo = boxes[None, None, :, 0, :2] - margin  # (1, 1, O, 2)
    hi = boxes[None, None, :, 1, :2] + margin
    inside = ((pts[:, :, None] > lo) & (pts[:, :, None] < hi)).all(-1)  # (T, M, O)
    in_room = ((pts > wall_margin) & (pts < size[:2] - wall_margin)).all(-1)  # (T, M)
    free = in_room & ~inside.any(-1)
    radius = np.linalg.norm(offset, axis=-1)  # (T,) metres per unit factor
    cost = np.abs(grid[None] - 1.0) * radius[:, None] + np.where(free, 0.0, 100.0)  # (T, M)
    n = len(offset)
    order = np.arange(2 * n) % n  # twice round, so the loop closes on itself
    total = cost[order[0]].copy()
    back = np.zeros((2 * n, len(grid)), dtype=np.int64)
    for k in range(1, 2 * n):  # a loop over frames, vectorised over M × M transitions
        t = order[k]
        step = (grid[None, :] - grid[:, None]) * radius[t]  # (M prev, M cur) metres
        trans = total[:, None] + 20.0 * step**2
        back[k] = trans.argmin(0)
        total = trans.min(0) + cost[t]
    pick = np.empty(2 * n, dtype=np.int64)
    pick[-1] = int(total.argmin())
    for k in range(2 * n - 1, 0, -1):
        pick[k - 1] = back[k, pick[k]]
    return grid[pick[n:]]


def _clear_height(
    xy: np.ndarray, z: np.ndarray, boxes: np.ndarray, clearance: float, height: tuple[float, float]
) -> np.ndarray:
    """(T,) camera heights raised to pass ``clearance`` above furniture within 0.3 m, smoothly."""
    near = (
        (xy[:, None] > boxes[None, :, 0, :2] - 0.3) & (xy[:, None] < boxes[None, :, 1, :2] + 0.3)
    ).all(-1)
    need = np.where(near, boxes[None, :, 1, 2] + clearance, 0.0).max(1, initial=0.0)  # (T,)
    need = np.maximum(need, np.roll(need, 1), out=None)
    need = np.maximum(need, np.roll(need, -1))
    raised = _smooth_loop(np.maximum(z, need)[:, None], 3)[:, 0]
    return np.clip(np.maximum(raised, need), *height)


def _smooth_loop(x: np.ndarray, width: int) -> np.ndarray:
    """Circular moving average of (T, C) along T."""
    if width <= 1 or len(x) < 3:
        return x
    kernel = np.ones(width) / width
    pad = np.concatenate([x[-width:], x, x[:width]], 0)
    out = np.stack([np.convolve(pad[:, c], kernel, mode="same") for c in range(x.shape[1])], -1)
    return out[width:-width]


def make_trajectory(
    layout: Layout,
    frames: int,
    loops: int,
    height: tuple[float, float],
    pitch_deg: tuple[float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """(T, 4, 4) float64 camera-to-world poses of a handheld scan walking ``loops`` times round.

    Each loop is a rounded rectangle inset from the walls (at least ~0.8 m) with a wobbling
    radius, shrunk or grown along the ray from the room centre where it would come within 0.4 m
    of furniture taller than ``TALL`` and raised to pass 0.45 m over lower furniture; the camera
    looks ahead and outwards at the furniture along the walls, pitched down within
    ``pitch_deg``, at a height within ``height``, with small per-frame shake (~1 cm, ~1°).
    """
    size = np.asarray(layout.size, np.float64)
    centre = size[:2] / 2
    boxes = _obstacles(layout)
    per_loop = np.diff(np.linspace(0, frames, loops + 1).round().astype(int))
    out = []
    start = rng.uniform(0, 2 * math.pi)
    for k, n in enumerate(per_loop):
        if n == 0:
            continue
        direction = 1.0 if k % 2 == 0 else -1.0
        inset = np.clip(0.3 * size[:2].min() + 0.15 * k, 0.8, 1.5)
        half = np.maximum(size[:2] / 2 - inset, 0.15)
        wobble_phase = rng.uniform(0, 6, 2)

        def loop(phase, half=half, wobble_phase=wobble_phase):
            wobble = (
                1
                + 0.08 * np.sin(2 * phase + wobble_phase[0])
                + 0.05 * np.sin(3 * phase + wobble_phase[1])
            )
            c, s = np.cos(phase), np.sin(phase)
            squircle = np.stack([np.sign(c) * np.abs(c) ** 0.6, np.sign(s) * np.abs(s) ** 0.6], -1)
            return half * squircle * wobble[:, None]  # (n, 2) from the room centre

        # frames evenly spaced along the loop's length, not its angle
        dense = start + direction * np.linspace(0, 2 * math.pi, 2049)
        arc = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(loop(dense), axis=0), axis=1))]
        )
        phase = np.interp(np.arange(n) / n * arc[-1], arc, dense)  # (n,)
        offset = loop(phase)
        lo_h, hi_h = height
        base = rng.uniform(lo_h + 0.1 * (hi_h - lo_h), hi_h - 0.1 * (hi_h - lo_h))
        z = np.clip(base + 0.1 * (hi_h - lo_h) * np.sin(2 * phase + rng.uniform(0, 6)), lo_h, hi_h)
        xy = centre + _free_radius(centre, offset, boxes, size, 0.4, 0.6)[:, None] * offset
        z = _clear_height(xy, z, boxes, 0.45, height)
        # look ahead along the loop, diagonally across the room at the contents near the walls
        ahead = direction * (1.3 + 0.5 * np.sin(phase + rng.uniform(0, 6)))
        target = centre + (size[:2] / 2 - 0.35) * np.stack(
            [np.cos(phase + ahead), np.sin(phase + ahead)], -1
        )
        yaw = np.arctan2(target[:, 1] - xy[:, 1], target[:, 0] - xy[:, 0])
        lo_p, hi_p = (math.radians(a) for a in pitch_deg)
        mid, amp = (lo_p + hi_p) / 2, (hi_p - lo_p) / 2
        pitch = mid + 0.8 * amp * np.sin(3 * phase + rng.uniform(0, 6))
        jitter = np.radians(1.0)
        yaw = yaw + rng.normal(0, jitter, n)
        pitch = np.clip(pitch + rng.normal(0, jitter, n), lo_p, hi_p)
        roll = rng.normal(0, jitter, n)
        pos = np.concatenate([xy, z[:, None]], -1) + rng.normal(0, 0.01, (n, 3))
        pos[:, 2] = np.clip(pos[:, 2], lo_h, hi_h)
        out.append(look_pose(pos, yaw, pitch, roll))
    return np.concatenate(out, 0)
