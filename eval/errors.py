"""The evaluation package's own error type: what a user sees when an input is wrong."""

from __future__ import annotations

from pathlib import Path


class EvalInputError(ValueError):
    """An evaluation input (array, file, folder, benchmark name) is not what was expected.

    The message says what was expected and what came; ``path`` names the offending file or folder
    when there is one and is prefixed to the message.

    Example:
        >>> str(EvalInputError("expected 3 lines; got 2", path="pred/scene0000_00.txt"))
        'pred/scene0000_00.txt: expected 3 lines; got 2'
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class EvalWarning(UserWarning):
    """Something in the inputs is suspicious but evaluation goes on (e.g. a missing prediction)."""
