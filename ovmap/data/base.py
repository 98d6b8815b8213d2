"""The dataset interface every `dataset=` option implements: named scenes, loaded one at a time."""

from __future__ import annotations

import abc
from collections.abc import Iterator

from ovmap.data.types import Scene, SceneStream


class Dataset(abc.ABC):
    """A collection of scenes, loaded lazily one at a time (a split never sits in memory)."""

    name: str = "dataset"

    @abc.abstractmethod
    def scene_names(self) -> list[str]:
        """Names of the scenes this dataset will yield, in run order."""

    @abc.abstractmethod
    def load_scene(self, name: str) -> Scene:
        """Loads one scene by name; raises ``InputError`` naming the root when it is unknown."""

    def stream(self, name: str) -> Scene | SceneStream:
        """The scene's frames for live mapping without a prior: the whole ``Scene`` (with its
        cloud and ground truth, for scoring) where loading it costs little, else a
        ``SceneStream`` of its frames alone (datasets that would fuse a mesh first)."""
        return self.load_scene(name)

    def __iter__(self) -> Iterator[Scene]:
        for name in self.scene_names():
            yield self.load_scene(name)

    def __len__(self) -> int:
        return len(self.scene_names())
