"""Files every part of adafuse writes and reads: atomic writes, JSON with a clear error, and a
digest of a set of tensors.

An atomic write goes to a temporary file in the same folder, is flushed to disk and renamed
over the target (``os.replace`` is atomic on one file system), so a reader, or a run killed at
any moment, sees the old file or the new one and never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from adafuse.core.errors import AdafuseError

__all__ = ["atomic_write_bytes", "atomic_write_text", "read_json", "tensor_digest",
           "write_json"]


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` (parent folders created) via a temporary file, fsync and an
    atomic rename; the temporary file is removed if anything fails, a kill included. Caches
    pass ``fsync=False``: after a power cut they are recomputed, so the flush is not worth
    its time there."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode())


def write_json(path: str | Path, obj: Any, *, indent: int = 2, sort_keys: bool = True) -> None:
    """Write ``obj`` as JSON (one trailing newline) atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")


def read_json(path: str | Path, what: str, *, hint: str = "") -> Any:
    """Parse the JSON file ``path``, or raise an `AdafuseError` that names the file, says
    that it is the ``what`` (e.g. "annotations") and what is wrong; ``hint`` (a sentence) is
    appended to the message, e.g. how to start again."""
    path = Path(path)
    suffix = f"; {hint}" if hint else ""
    if not path.is_file():
        raise AdafuseError(f"{path}: no such {what} file{suffix}")
    try:
        with path.open("rb") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise AdafuseError(f"{path}: not valid JSON ({exc.msg}; line {exc.lineno}, column "
                           f"{exc.colno}){suffix}") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise AdafuseError(f"{path}: cannot read the {what} file ({reason}){suffix}") from None


def tensor_digest(tensors: dict[str, Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes of ``tensors`` in sorted name order: equal
    for equal weights whatever the file they came from."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
