"""Caches as wrappers around a stage: per-scene folders keyed by what the output depends on.

Both caches follow one pattern (``SceneCache``): the wrapper has its inner stage's interface;
``prepare(scene)`` opens ``<cache_dir>/<scene>/<folder>/`` (``folder`` hashes the inner stage's
``cache_key()``), writing ``cache_key.txt`` there once so a folder says what it holds; each call
then reads the frame's file when it exists (a hit) or computes it with the inner stage and writes
it atomically (a miss). A frame counts as cached exactly when its file exists, so a killed run
leaves nothing a later run would trust, and a miss returns exactly what a later hit reads.

- ``CachingSegmenter``: 2D masks, ``<cache_dir>/<scene>/<key>/<frame>.png`` (+ ``.json``
  scores), ``key`` hashing a format tag and the segmenter's ``cache_key()``.
- ``CachingDepth``: the synthetic depth I_d' of a ``DepthStage``,
  ``<cache_dir>/<scene>/depth-<key>/<frame>-<camera hash>-<H>x<W>.npy``, ``key`` hashing the
  cloud and the stage's render settings. Its mode and rule are applied to what comes back, so
  ``synthetic`` and ``supplemented`` (either rule) share renders.

The job switches them on in one place (``ovmap.job.build_job``, from ``cache_dir=``): masks with
``cached_segmenter``, the pipeline's depth stage with ``cache_depth_of``.
"""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter
from ovmap.segment2d.precomputed import read_masks2d, trim_unpainted_ids, write_masks2d
from ovmap.stages.depth import DepthStage, same_cloud
from ovmap.utils.io import atomic_path, write_text_atomic

KEY_FILE = "cache_key.txt"

_MASKS_FORMAT = "masks2d-v2"


class SceneCache:
    """What every cache wrapper shares: its root, the open scene's folder and hit/miss counts.

    Args:
        cache_dir: root of the cache.

    Attributes:
        folder: the folder of the scene last prepared (None before ``prepare``).
        hits: frames read back from the cache.
        misses: frames computed by the inner stage (and written to the cache).
    """

    def __init__(self, cache_dir: str | Path):
        self.cache_dir = Path(cache_dir)
        self.folder: Path | None = None
        self.hits = 0
        self.misses = 0

    def open_folder(self, scene: str, name: str, key_text: str) -> Path:
        """Makes ``<cache_dir>/<scene>/<name>/`` the open folder, with ``cache_key.txt``
        holding ``key_text`` (written once, atomically)."""
        folder = self.cache_dir / scene / name
        folder.mkdir(parents=True, exist_ok=True)
        key_file = folder / KEY_FILE
        if not key_file.is_file():
            write_text_atomic(key_file, key_text + "\n")
        self.folder = folder
        return folder


class CachingSegmenter(SceneCache, Segmenter):
    """Wraps a segmenter; its masks are cached per scene under a hash of its ``cache_key()``.

    The files are the precomputed-mask format (``write_masks2d``: scores first, PNG last), so a
    frame is cached exactly when its PNG exists. A miss returns what a later hit reads back
    (trailing ids without pixels dropped, as the file format stores them), so a first run and
    a resumed one give identical maps.

    Args:
        inner: the segmenter whose masks are cached.
        cache_dir: root of the cache.
    """

    def __init__(self, inner: Segmenter, cache_dir: str | Path):
        super().__init__(cache_dir)
        self.inner = inner
        self.name = f"cached-{inner.name}"
        self._count_lock = threading.Lock()
        # The format tag keeps caches written before score files were strict (trailing scores of
        # unpainted ids, SAM scores above 1) out of use: they are re-segmented, not rejected.
        self.key = hashlib.sha1(f"{_MASKS_FORMAT}|{inner.cache_key()}".encode()).hexdigest()[:12]

    def prepare(self, scene: Scene) -> None:
        self.inner.prepare(scene)
        self.open_folder(scene.name, self.key, self.inner.cache_key())

    @property
    def threadsafe(self) -> bool:  # type: ignore[override]
        return self.inner.threadsafe  # a hit reads files; a miss runs the inner segmenter

    def __call__(self, frame: Frame) -> Masks2D:
        if self.folder is None:
            raise InputError("CachingSegmenter.prepare(scene) must be called before segmenting")
        if (self.folder / f"{frame.name}.png").is_file():
            with self._count_lock:
                self.hits += 1
            return read_masks2d(self.folder, frame.name)
        with self._count_lock:
            self.misses += 1
        masks = trim_unpainted_ids(self.inner(frame))  # what write_masks2d stores
        write_masks2d(self.folder, frame.name, masks)
        return masks

    def cache_key(self) -> str:
        return self.inner.cache_key()


class CachingDepth(SceneCache):
    """Wraps a depth stage; the synthetic depth of each frame is cached per scene.

    The folder key hashes the prepared cloud's coordinates and the stage's ``cache_key()``
    (spacing, splat settings, normals; or the dense cloud's settings and fused frames; the
    millimetre rounding when on); a frame's file name carries a hash of its intrinsics
    and pose and its size, so a moved camera misses. Raw depth is never cached (``raw`` mode
    opens no folder), nor is a call with a cloud other than the one ``prepare`` saw.

    Args:
        inner: the depth stage whose synthetic depth is cached.
        cache_dir: root of the cache.
    """

    def __init__(self, inner: DepthStage, cache_dir: str | Path):
        super().__init__(cache_dir)
        self.inner = inner
        self._points: Tensor | None = None  # the cloud the open folder belongs to

    @property
    def mode(self) -> str:
        return self.inner.mode

    def prepare(self, scene: Scene) -> None:
        self.inner.prepare(scene)
        self.folder = self._points = None
        if self.inner.mode == "raw":
            return
        cloud = hashlib.sha1(scene.points.detach().cpu().numpy().tobytes())
        settings = self.inner.cache_key()
        key = cloud.copy()
        key.update(settings.encode())
        self.open_folder(
            scene.name,
            f"depth-{key.hexdigest()[:12]}",
            f"cloud sha1 {cloud.hexdigest()} ({scene.num_points} points); "
            f"{self.inner.cache_key_legend()} = {settings}",
        )
        self._points = scene.points

    def __call__(self, points: Tensor, frames: list[Frame]) -> Tensor:
        """The inner stage's depth of a batch (see ``DepthStage.__call__``), its synthetic
        depth read from the cache where present."""
        if self.folder is None or not same_cloud(self._points, points):
            return self.inner(points, frames)
        size = self.inner.depth_size(frames)
        paths = [self.folder / f"{depth_file_stem(f)}.npy" for f in frames]
        missing = [i for i, p in enumerate(paths) if not p.is_file()]
        synthetic = torch.zeros((len(frames), *size), dtype=torch.float32, device=points.device)
        if missing:
            rendered = self.inner.synthetic(points, [frames[i] for i in missing])  # (M, H, W)
            for j, i in enumerate(missing):
                synthetic[i] = rendered[j]
                with atomic_path(paths[i]) as tmp:
                    np.save(tmp, rendered[j].cpu().numpy())
        for i, p in enumerate(paths):
            if i not in missing:
                synthetic[i] = torch.from_numpy(np.load(p)).to(points.device)
        self.misses += len(missing)
        self.hits += len(frames) - len(missing)
        return self.inner.from_synthetic(frames, synthetic)


def depth_file_stem(frame: Frame) -> str:
    """Cache file stem of a frame's synthetic depth: its name, a hash of its camera (a moved
    camera misses) and its depth size."""
    cam = torch.cat([frame.K.reshape(-1), frame.cam_to_world.reshape(-1)]).double().cpu().numpy()
    h, w = frame.image_size
    return f"{frame.name}-{hashlib.sha1(cam.tobytes()).hexdigest()[:8]}-{h}x{w}"


def cached_segmenter(segmenter: Segmenter, cache_dir: str | Path | None) -> Segmenter:
    """``segmenter`` wrapped in a ``CachingSegmenter`` when ``cache_dir`` is set and its masks
    are worth caching (``segmenter.cacheable``; precomputed masks already are files)."""
    if cache_dir and segmenter.cacheable:
        return CachingSegmenter(segmenter, cache_dir)
    return segmenter


def cache_depth_of(pipeline: object) -> object:
    """Wraps the pipeline's depth stage (``pipeline.depth``, when it has one) in a
    ``CachingDepth`` under the stage's ``cache_dir`` (``depth.cache_dir``, by default the
    top-level ``cache_dir``); ``raw`` depth is never rendered, so it is left as it is.

    Returns:
        ``pipeline``, changed in place.
    """
    depth = getattr(pipeline, "depth", None)
    if isinstance(depth, DepthStage) and depth.cache_dir is not None and depth.mode != "raw":
        pipeline.depth = CachingDepth(depth, depth.cache_dir)
    return pipeline
