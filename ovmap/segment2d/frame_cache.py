"""A per-scene cache of frames and their 2D masks as memory-mapped .npy arrays, read lazily.

It lives with the segmenters, not in ``ovmap.data``, because it stores a segmenter's masks (and
its cache key) beside the frames.

Used by benchmarks ("masks precomputed") and sweeps, so expensive inputs (rendered synthetic frames,
segmenter output) are produced once. A cache folder is written under a temporary name and renamed
when complete, so a killed run never leaves a cache that a later run trusts.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from ovmap.data.types import Frame, FrameSource, LazyImage, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter

_FORMAT = 1


def write_frame_cache(scene: Scene, folder: str | Path, segmenter: Segmenter | None = None) -> Path:
    """Renders/reads every frame of ``scene`` once and stores depth, rgb, poses (and masks).

    Args:
        scene: the scene whose frames are cached (frames must share one size).
        folder: destination folder; replaced atomically when complete.
        segmenter: when given, its masks of every frame are cached too.

    Returns:
        ``folder``.
    """
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    n = len(scene.frames)
    first = scene.frames[0]
    h, w = first.image_size
    hc, wc = first.rgb.shape[:2]
    depth = np.lib.format.open_memmap(tmp / "depth.npy", "w+", np.float32, (n, h, w))
    rgb = np.lib.format.open_memmap(tmp / "rgb.npy", "w+", np.uint8, (n, hc, wc, 3))
    labels = (
        np.lib.format.open_memmap(tmp / "labels.npy", "w+", np.int32, (n, hc, wc))
        if segmenter is not None
        else None
    )
    K = np.zeros((n, 3, 3), np.float32)
    rgb_K = np.zeros((n, 3, 3), np.float32)
    poses = np.zeros((n, 4, 4), np.float32)
    names, scores = [], []
    if segmenter is not None:
        segmenter.prepare(scene)
    for i in range(n):
        f = first if i == 0 else scene.frames[i]
        if f.image_size != (h, w) or tuple(f.rgb.shape[:2]) != (hc, wc):
            raise InputError(f"scene {scene.name}: frame {f.name} differs in size from frame 0")
        depth[i], rgb[i] = f.depth.numpy(), f.rgb.numpy()
        K[i], rgb_K[i], poses[i] = f.K.numpy(), f.color_K.numpy(), f.cam_to_world.numpy()
        names.append(f.name)
        if labels is not None:
            m = segmenter(f)
            labels[i] = m.labels.numpy()
            scores.append(m.scores.tolist())
    for arr in (depth, rgb, labels):
        if arr is not None:
            arr.flush()
    np.save(tmp / "K.npy", K)
    np.save(tmp / "rgb_K.npy", rgb_K)
    np.save(tmp / "poses.npy", poses)
    meta = {
        "format": _FORMAT,
        "scene": scene.name,
        "names": names,
        "scores": scores,
        "segmenter": segmenter.cache_key() if segmenter is not None else None,
    }
    (tmp / "meta.json").write_text(json.dumps(meta))
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def _read_meta(folder: Path) -> dict:
    path = folder / "meta.json"
    if not path.is_file():
        raise InputError("not a complete frame cache (meta.json missing)", path=folder)
    meta = json.loads(path.read_text())
    if meta.get("format") != _FORMAT:
        raise InputError(f"frame cache format {meta.get('format')} is not {_FORMAT}", path=folder)
    return meta


class CachedFrameSource(FrameSource):
    """Frames of a cache folder, read lazily from memory-mapped arrays."""

    threadsafe_load = True  # file reads and decoding only

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        meta = _read_meta(self.folder)
        self.names = meta["names"]
        self._K = np.load(self.folder / "K.npy")
        self._rgb_K = np.load(self.folder / "rgb_K.npy")
        self._poses = np.load(self.folder / "poses.npy")
        self._depth = np.load(self.folder / "depth.npy", mmap_mode="r")
        self._rgb = np.load(self.folder / "rgb.npy", mmap_mode="r")

    def __len__(self) -> int:
        return len(self.names)

    def load(self, i: int) -> Frame:
        depth = torch.from_numpy(np.array(self._depth[i]))
        size = tuple(self._rgb.shape[1:3])
        rgb = LazyImage(size, lambda: torch.from_numpy(np.array(self._rgb[i])), str(self.folder))
        same = size == tuple(depth.shape)
        return Frame(
            rgb=rgb,
            depth=depth,
            K=torch.from_numpy(self._K[i]),
            cam_to_world=torch.from_numpy(self._poses[i]),
            index=i,
            name=self.names[i],
            rgb_K=None if same else torch.from_numpy(self._rgb_K[i]),
        )

    def poses(self) -> torch.Tensor:
        return torch.from_numpy(self._poses.copy())

    def intrinsics(self) -> torch.Tensor:
        return torch.from_numpy(self._K.copy())


class FrameCacheSegmenter(Segmenter):
    """Masks of a frame cache (``write_frame_cache`` with a segmenter), looked up by frame index.

    Not ``ovmap.caches.CachingSegmenter``, which wraps a segmenter and caches its masks per
    scene as it runs (``cache_dir=``); this one only reads what a frame cache holds.
    """

    name = "cached"
    threadsafe = True  # reads of memory-mapped arrays

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        meta = _read_meta(self.folder)
        if meta["segmenter"] is None:
            raise InputError("this frame cache holds no masks", path=self.folder)
        self._key = meta["segmenter"]
        self._scores = meta["scores"]
        self._labels = np.load(self.folder / "labels.npy", mmap_mode="r")

    def __call__(self, frame: Frame) -> Masks2D:
        i = frame.index
        return Masks2D(
            labels=torch.from_numpy(np.array(self._labels[i])),
            scores=torch.tensor(self._scores[i], dtype=torch.float32),
        )

    def cache_key(self) -> str:
        return self._key
