"""A per-scene cache of 2D masks keyed by the segmenter's config, in the precomputed-mask format.

Sweeps over later stages (merge threshold, depth mode) then segment each frame once: the first run
writes ``<cache_dir>/<scene>/<key>/<frame>.png`` (+ ``.json`` scores), later runs read them.
Each frame's files are written atomically (scores first, PNG last), so a frame counts as cached
exactly when its PNG exists, and a killed run leaves nothing a later run would trust.
A miss returns exactly what a later hit reads back (trailing ids without pixels dropped, as the
file format stores them), so a first run and a resumed one give identical maps.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ovmap.data.types import Frame, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.segment2d.base import Segmenter
from ovmap.segment2d.precomputed import read_masks2d, trim_unpainted_ids, write_masks2d
from ovmap.utils.io import write_text_atomic

_FORMAT = "masks2d-v2"


class CachingSegmenter(Segmenter):
    """Wraps a segmenter; its masks are cached per scene under a hash of its ``cache_key()``.

    Args:
        inner: the segmenter whose masks are cached.
        cache_dir: root of the cache.
    """

    def __init__(self, inner: Segmenter, cache_dir: str | Path):
        self.inner = inner
        self.cache_dir = Path(cache_dir)
        self.name = f"cached-{inner.name}"
        # The format tag keeps caches written before score files were strict (trailing scores of
        # unpainted ids, SAM scores above 1) out of use: they are re-segmented, not rejected.
        self.key = hashlib.sha1(f"{_FORMAT}|{inner.cache_key()}".encode()).hexdigest()[:12]
        self._folder: Path | None = None
        self.hits = 0
        self.misses = 0

    def prepare(self, scene: Scene) -> None:
        self.inner.prepare(scene)
        self._folder = self.cache_dir / scene.name / self.key
        self._folder.mkdir(parents=True, exist_ok=True)
        key_file = self._folder / "cache_key.txt"
        if not key_file.is_file():
            write_text_atomic(key_file, self.inner.cache_key() + "\n")

    def __call__(self, frame: Frame) -> Masks2D:
        if self._folder is None:
            raise InputError("CachingSegmenter.prepare(scene) must be called before segmenting")
        if (self._folder / f"{frame.name}.png").is_file():
            self.hits += 1
            return read_masks2d(self._folder, frame.name)
        self.misses += 1
        masks = trim_unpainted_ids(self.inner(frame))  # what write_masks2d stores
        write_masks2d(self._folder, frame.name, masks)
        return masks

    def cache_key(self) -> str:
        return self.inner.cache_key()
