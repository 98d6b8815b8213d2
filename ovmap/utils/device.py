"""Where the pipeline runs: one ``device`` setting (``cpu``, ``cuda``, ``cuda:1`` or ``auto``)."""

from __future__ import annotations

import torch

from ovmap.errors import InputError


def resolve_device(spec: str | torch.device | None) -> torch.device:
    """The torch device named by the config's ``device`` (None and ``auto``: CUDA if available).

    Raises:
        InputError: unknown name, or CUDA asked for where this torch cannot use it.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if spec is None or (isinstance(spec, str) and spec.strip().lower() == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError) as exc:
        raise InputError(
            f"device must be cpu, cuda, cuda:<index> or auto; got {spec!r} ({exc})"
        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = torch.version.cuda
            why = (
                f"this torch ({torch.__version__}) is a CPU-only build"
                if build is None
                else f"this torch ({torch.__version__}, CUDA {build}) sees no GPU"
            )
            raise InputError(f"device={spec} asked for, but {why}; use device=cpu or device=auto")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise InputError(f"device={spec} asked for, but only {count} GPU(s) are visible")
    elif device.type != "cpu":
        raise InputError(f"device must be cpu, cuda, cuda:<index> or auto; got {spec!r}")
    return device
