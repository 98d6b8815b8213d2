"""The embedded synthetic benchmark: procedural furnished rooms, dense meshes and lazy RGB-D scans."""

from ovmap.data.synthetic.artefacts import SensorArtefacts, apply_sensor_artefacts
from ovmap.data.synthetic.dataset import (
    SyntheticDataset,
    make_synthetic_layout,
    make_synthetic_scene,
)
from ovmap.data.synthetic.presets import PRESETS, SyntheticPreset, resolve_preset
from ovmap.data.synthetic.render import RenderLayers, SyntheticFrameSource
from ovmap.data.synthetic.trajectory import scannet_intrinsics

__all__ = [
    "PRESETS",
    "RenderLayers",
    "SensorArtefacts",
    "SyntheticDataset",
    "SyntheticFrameSource",
    "SyntheticPreset",
    "apply_sensor_artefacts",
    "make_synthetic_layout",
    "make_synthetic_scene",
    "resolve_preset",
    "scannet_intrinsics",
]
