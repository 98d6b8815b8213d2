"""One ``FrameSource`` for every layout of image files on disk: ScanNet's SensReader export,
Replica's NICE-SLAM folders and your own ``color/`` + ``depth/`` folders.

Each frame is a colour image (decoded lazily, ``LazyImage``), a 16-bit depth PNG
(``read_depth``), a camera-to-world pose and the intrinsics; every image is checked against
the size the layout fixes (the scene's first frame's, or the dataset's configured size).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

from ovmap.data.checks import check_frame_size
from ovmap.data.imageio import ZeroDepthWatch, lazy_color, read_depth
from ovmap.data.types import Frame, FrameSource
from ovmap.errors import InputError


class ImageFolderFrameSource(FrameSource):
    """Lazy frames of one scene's image files: ``load(i)`` decodes the depth PNG and reads the
    colour image's header (the colour is decoded when first used); poses and intrinsics are
    read once, by the dataset. ``load`` may run in worker threads.

    Args:
        stems: frame names (``Frame.name``), in order.
        colors, depths: the colour and depth image of each frame.
        poses: (T, 4, 4) float32 camera-to-world.
        K: (3, 3) float32 intrinsics of the depth images.
        rgb_K: (3, 3) float32 intrinsics of the colour images; None = the depth's (same size).
        depth_size, color_size: (H, W) every depth / colour image must have; None = unchecked.
        depth_scale: depth PNG value per metre (1000 = millimetres).
        sizes_from: where the sizes come from, for the error: ``first`` (the scene's first
            frame's) or ``config`` (the dataset's configured width and height).
    """

    threadsafe_load = True  # file reads and decoding only

    def __init__(
        self,
        stems: list[str],
        colors: list[Path],
        depths: list[Path],
        poses: Tensor,
        K: Tensor,
        rgb_K: Tensor | None,
        depth_size: tuple[int, int] | None,
        color_size: tuple[int, int] | None,
        depth_scale: float,
        sizes_from: Literal["first", "config"] = "first",
    ):
        if not len(stems) == len(colors) == len(depths) == poses.shape[0]:
            raise InputError(
                f"frame lists disagree: {len(stems)} names, {len(colors)} colour and "
                f"{len(depths)} depth images, {poses.shape[0]} poses"
            )
        self.stems, self.colors, self.depths = list(stems), list(colors), list(depths)
        self._poses, self.K, self.rgb_K = poses, K, rgb_K
        self.depth_size, self.color_size = depth_size, color_size
        self.depth_scale = float(depth_scale)
        self.sizes_from = sizes_from
        folder = self.depths[0].parent if self.depths else Path(".")
        self._zero_depth = ZeroDepthWatch(folder, len(self.stems))

    def __len__(self) -> int:
        return len(self.stems)

    def _check_size(self, got: tuple[int, ...], want, path: Path, what: str) -> None:
        if self.sizes_from == "first":
            check_frame_size(got, want, path, what, self.stems[0])
        elif want is not None:
            check_configured_size(got, want, path, what)

    def load(self, i: int) -> Frame:
        rgb = lazy_color(self.colors[i])  # decoded only if something uses the colour
        depth = read_depth(self.depths[i], self.depth_scale)
        self._check_size(rgb.size, self.color_size, self.colors[i], "colour")
        self._check_size(tuple(depth.shape), self.depth_size, self.depths[i], "depth")
        self._zero_depth.saw(i, depth)
        return Frame(
            rgb=rgb,
            depth=depth,
            K=self.K.clone(),
            cam_to_world=self._poses[i].clone(),
            index=i,
            name=self.stems[i],
            rgb_K=None if self.rgb_K is None else self.rgb_K.clone(),
        )

    def poses(self) -> Tensor:
        return self._poses.clone()

    def intrinsics(self) -> Tensor:
        return self.K.expand(len(self), 3, 3).clone()


def check_configured_size(
    got: tuple[int, ...], want: tuple[int, int], path: str | Path, what: str
) -> None:
    """Checks an image's (H, W) against the dataset's configured size.

    Raises:
        InputError: naming ``path`` and both sizes (W×H).

    Example:
        >>> check_configured_size((680, 1200), (680, 1200), "depth000000.png", "depth")
    """
    if tuple(got) != tuple(want):
        raise InputError(
            f"{what} image is {got[1]}×{got[0]} (W×H) but the dataset is configured for "
            f"{want[1]}×{want[0]} (width × height)",
            path=path,
        )


def same_camera(
    depth_K: Tensor, color_K: Tensor, depth_size: tuple[int, int], color_size: tuple[int, int]
) -> bool:
    """Whether the colour images are the depth images' camera (same size and intrinsics), so
    frames carry no ``rgb_K`` of their own."""
    return tuple(depth_size) == tuple(color_size) and bool(torch.equal(depth_K, color_K))
