"""The embedded synthetic benchmark: procedural furnished rooms, dense meshes, lazy RGB-D scans and
the simulated CropFormer-like segmenter that reads their instance images."""

from ovmap.synthetic.artefacts import SensorArtefacts, apply_sensor_artefacts
from ovmap.synthetic.dataset import (
    SyntheticDataset,
    make_synthetic_layout,
    make_synthetic_scene,
)
from ovmap.synthetic.presets import PRESETS, SyntheticPreset, resolve_preset
from ovmap.synthetic.render import RenderLayers, SyntheticFrameSource
from ovmap.synthetic.segmenter import SimulatedMasks, SimulatedSegmenter
from ovmap.synthetic.trajectory import scannet_intrinsics

__all__ = [
    "PRESETS",
    "RenderLayers",
    "SensorArtefacts",
    "SimulatedMasks",
    "SimulatedSegmenter",
    "SyntheticDataset",
    "SyntheticFrameSource",
    "SyntheticPreset",
    "apply_sensor_artefacts",
    "make_synthetic_layout",
    "make_synthetic_scene",
    "resolve_preset",
    "scannet_intrinsics",
]
