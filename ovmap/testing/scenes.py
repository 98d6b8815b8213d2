"""Scene transforms for tests and benchmarks."""

from __future__ import annotations

import dataclasses

from ovmap.data.types import Frame, ListFrameSource, Scene


def upscale_color(scene: Scene, factor: int) -> Scene:
    """The scene with colour images ``factor`` times larger, by pixel repetition, and ``rgb_K``
    to match; depth, poses, points, GT, superpoints and meta are unchanged. Frames are read
    once and held.

    The synthetic presets render colour at depth's size; ``factor=2`` on the ``scannet`` preset
    gives 1280×960 colour beside 640×480 depth, like ScanNet's 1296×968 / 640×480.
    """
    if not isinstance(factor, int) or factor < 1:
        raise ValueError(f"factor must be an int >= 1; got {factor!r}")
    frames = []
    for i in range(len(scene.frames)):
        f = scene.frames[i]
        rgb = f.rgb.repeat_interleave(factor, 0).repeat_interleave(factor, 1)
        K = (f.K if f.rgb_K is None else f.rgb_K).clone()
        K[:2] *= factor
        K[:2, 2] += (factor - 1) / 2  # pixel centres: u' = factor * u + (factor - 1) / 2
        frames.append(Frame(rgb, f.depth, f.K, f.cam_to_world, f.index, f.name, K, f.instance_ids))
    return dataclasses.replace(scene, frames=ListFrameSource(frames))
