"""The optional extras of ``pyproject.toml``: a feature's import fails with the extra to install.

``pip install 'ovmap[live]'`` (rosbags for ``dataset=rosbag``, rerun-sdk for ``ovmap-live
viz=rerun``), ``ovmap[view]`` (viser for ``ovmap-view``), ``ovmap[sam]`` (segment-anything for
``segmenter=sam`` and the SAM re-masking of embeds); ``make setup`` installs them all.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ovmap.errors import MissingExtraError

EXTRAS = {
    "rosbags": ("live", "rosbags"),
    "rerun": ("live", "rerun-sdk"),
    "viser": ("view", "viser"),
    "segment_anything": ("sam", "segment-anything"),
}
"""Top-level module → (the extra that installs it, its package on PyPI)."""


def require(module: str, feature: str) -> ModuleType:
    """Imports ``module`` (a dotted name under one of ``EXTRAS``) for ``feature``.

    Raises:
        MissingExtraError: it is not installed; the message names the extra.

    Example:
        >>> require("numpy", "a doctest").__name__
        'numpy'
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        top = module.split(".")[0]
        if top not in EXTRAS:
            raise
        extra, package = EXTRAS[top]
        raise MissingExtraError(
            f"{feature} needs {package}, which is not installed: pip install 'ovmap[{extra}]' "
            f"(make setup installs every extra); {err}"
        ) from err
