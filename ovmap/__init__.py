"""ovmap: open-vocabulary zero-shot 3D instance segmentation maps from posed RGB-D scans."""

from ovmap.errors import InputError, OvmapError

__all__ = ["InputError", "OvmapError"]
__version__ = "0.1.0"
