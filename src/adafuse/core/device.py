"""The one reading of a ``--device`` / ``device=`` setting, and the CPU threads of a piece of
work (torch's and OpenCV's together: flow and image decoding use OpenCV's own pool)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import cv2
import torch

from adafuse.core.errors import AdafuseError

__all__ = ["cpu_threads", "resolve_device", "set_cpu_threads"]


def set_cpu_threads(threads: int) -> None:
    """torch's intra-op threads and OpenCV's threads, both ``threads`` (a worker process's
    share of the CPU, for the rest of the process)."""
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


@contextlib.contextmanager
def cpu_threads(threads: int | None) -> Iterator[None]:
    """`set_cpu_threads` inside the block, both counts restored after it, also when it
    raises; None leaves them as they are."""
    before = (torch.get_num_threads(), cv2.getNumThreads())
    if threads:
        set_cpu_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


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
