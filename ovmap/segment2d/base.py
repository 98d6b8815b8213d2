"""The interface every class-agnostic 2D mask source implements (`segmenter=simulated|precomputed|sam`)."""

from __future__ import annotations

import abc
from collections.abc import Mapping

from ovmap.data.types import Frame, Masks2D, Scene, SceneStream


class Segmenter(abc.ABC):
    """A class-agnostic 2D mask source: one frame in, that frame's masks out.

    Implementations return masks at the frame's colour-image resolution (``frame.color_size``),
    with ids 1..M ordered by descending score, and describe their configuration in
    ``cache_key()`` so masks can be cached per configuration.

    Attributes:
        name: short name of the mask source (``"simulated"``, ``"precomputed"``, ``"sam"``).
        cacheable: whether ``cache_dir=`` should keep this segmenter's masks; False for sources
            that read masks already on disk.
        threadsafe: whether frames may be segmented in worker threads, several at once (the
            pipelines then segment frames ahead, beside the frames' loading): true for sources
            that read files; false for models (which have their own device and threads).
    """

    name: str = "segmenter"
    cacheable: bool = True
    threadsafe: bool = False

    @abc.abstractmethod
    def __call__(self, frame: Frame) -> Masks2D:
        """Segments one frame.

        Args:
            frame: the posed RGB-D frame; ``rgb`` is (H, W, 3) uint8.

        Returns:
            ``Masks2D`` with ``labels`` (H, W) int32 (0 = no mask, 1..M) and ``scores`` (M,)
            float32, at the colour image's size.
        """

    def prepare(self, scene: Scene | SceneStream) -> None:  # noqa: B027 - an optional hook
        """Called once per scene before its frames are segmented (e.g. to find its mask folder).

        Live mapping without a prior passes a ``SceneStream`` (name, frames and meta, no cloud):
        a segmenter must not need more than those of the scene."""

    @abc.abstractmethod
    def cache_key(self) -> str:
        """A string that changes whenever the masks this segmenter produces would change."""


def format_cache_key(name: str, params: Mapping[str, object]) -> str:
    """Formats a readable, order-independent cache key ``name(k1=v1,k2=v2,...)``.

    Keys are sorted; values are written with ``repr`` so ``1`` and ``1.0`` differ only when
    the configured types differ. Hash the key where a short file name is needed.

    Example:
        >>> format_cache_key("simulated", {"seed": 0, "noise": 1.0})
        'simulated(noise=1.0,seed=0)'
    """
    body = ",".join(f"{k}={params[k]!r}" for k in sorted(params))
    return f"{name}({body})"
