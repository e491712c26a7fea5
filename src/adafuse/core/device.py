"""The one reading of a ``--device`` / ``device=`` setting."""

from __future__ import annotations

import torch

from adafuse.core.errors import AdafuseError

__all__ = ["resolve_device"]


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> ``cuda:<local_rank>`` if CUDA is available, else ``cpu``; ``cuda`` ->
    ``cuda:<local_rank>`` (the process's GPU under torchrun); ``cuda:N`` and ``cpu`` as they
    are. Anything else, or CUDA asked for on a machine without it, raises `AdafuseError`."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise AdafuseError(f"device {name!r}: CUDA is not available on this machine")
        return torch.device(name if ":" in name else f"cuda:{local_rank}")
    raise AdafuseError(f"device {name!r}: use auto, cpu, cuda or cuda:N")
