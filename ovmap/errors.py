"""The project's own error types: what a user sees when an input is wrong."""

from __future__ import annotations

from pathlib import Path


class OvmapError(Exception):
    """Base class of every error ovmap raises on purpose."""


class InputError(OvmapError, ValueError):
    """An input (tensor, file, config value) is not what the function expects.

    The message says what was expected and what came; ``path`` names the offending file when
    there is one, and is prefixed to the message.

    Example:
        >>> str(InputError("depth must be (H, W); got (3, 4, 5)", path="scene/depth/0.png"))
        'scene/depth/0.png: depth must be (H, W); got (3, 4, 5)'
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class MissingExtraError(OvmapError, ImportError):
    """A feature's optional dependency is not installed; the message names the extra of
    ``pyproject.toml`` that installs it (``ovmap.utils.extras``)."""
