"""Scenes in: core types, loaders and the embedded synthetic benchmark."""

from ovmap.data.base import Dataset
from ovmap.data.types import (
    Frame,
    FrameSource,
    GroundTruth,
    ListFrameSource,
    Masks2D,
    Scene,
    SceneStream,
)

__all__ = [
    "Dataset",
    "Frame",
    "FrameSource",
    "GroundTruth",
    "ListFrameSource",
    "Masks2D",
    "Scene",
    "SceneStream",
]
