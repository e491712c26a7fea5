"""Bad input in real datasets: one-line errors naming the file (and line), or, with
``--skip-bad``, warnings and a final count; and checked image readers.

Every malformed input becomes a `BadInputError` whose message starts with ``FILE:LINE:`` (or
``FILE:`` where a line means nothing, e.g. an image). A `ProblemLog` decides what happens to it:
raise it (the default) or record it, warn and let the caller skip the bad item (``--skip-bad``).
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError

__all__ = [
    "BadInputError",
    "ProblemLog",
    "bad",
    "finite_number",
    "quiet_opencv",
    "read_color",
    "read_depth16",
    "read_any",
    "read_grey",
]

_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


class BadInputError(AdafuseError):
    """A malformed input file: the message names the file, the line where there is one, and
    what is wrong."""


def bad(path: str | Path, message: str, line: int | None = None) -> BadInputError:
    """A `BadInputError` reading ``PATH:LINE: message`` (``PATH: message`` without a line)."""
    where = f"{path}:{line}" if line is not None else f"{path}"
    return BadInputError(f"{where}: {message}")


def finite_number(token: str, what: str, path: str | Path, line: int | None = None) -> float:
    """``token`` as a float; BadInputError (``PATH:LINE: WHAT is not a number``, or not
    finite) otherwise."""
    try:
        value = float(token)
    except ValueError:
        raise bad(path, f"{what} is not a number: {token!r}", line) from None
    if not math.isfinite(value):
        raise bad(path, f"{what} is not finite: {token!r}", line)
    return value


class ProblemLog:
    """Collects bad input.

    Args:
        skip_bad: False: `report` raises the error (conversion stops). True: it records the
            message, calls ``warn`` with it and returns, and the caller skips the bad item.
        warn: called with each recorded message (e.g. printing ``warning: ...``); None: silent.

    Attributes:
        messages: the recorded messages, in order.
        notes: counts of things that are not errors but worth a line in the summary (e.g.
            ``"boxes outside the image dropped"``).
    """

    def __init__(self, *, skip_bad: bool, warn: Callable[[str], None] | None = None) -> None:
        self.skip_bad = skip_bad
        self.warn = warn
        self.messages: list[str] = []
        self.notes: Counter[str] = Counter()

    def report(self, error: BadInputError) -> None:
        if not self.skip_bad:
            raise error
        self.messages.append(str(error))
        if self.warn is not None:
            self.warn(str(error))

    def note(self, what: str, n: int = 1) -> None:
        self.notes[what] += n

    @property
    def count(self) -> int:
        return len(self.messages)


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own stderr lines (e.g. ``imread_(...): can't read data``) while we
    turn its failures into our one-line errors; the previous log level is restored."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:
        yield
        return
    previous = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(previous)


def _check_complete(path: Path) -> None:
    if not path.is_file():
        raise bad(path, "no such file")
    if path.stat().st_size == 0:
        raise bad(path, "empty file")
    if path.suffix.lower() == ".png":
        # libpng decodes some truncated files without complaint; a complete PNG ends with the
        # 12-byte IEND chunk.
        with open(path, "rb") as fh:
            fh.seek(max(0, path.stat().st_size - len(_PNG_END)))
            if fh.read() != _PNG_END:
                raise bad(path, "truncated PNG (no IEND chunk at the end)")


def read_any(path: str | Path) -> np.ndarray:
    """The image as stored (cv2.IMREAD_UNCHANGED: (H, W) or (H, W, C), uint8 or uint16, colour
    in BGR order). Raises BadInputError for a missing, empty, truncated or undecodable file."""
    path = Path(path)
    _check_complete(path)
    with quiet_opencv():
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise bad(path, "unreadable or truncated image (OpenCV cannot decode it)")
    return img


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR. Raises BadInputError unless the file is an 8-bit colour image (a
    grey or 16-bit file is an error: it is most likely the wrong file)."""
    img = read_any(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise bad(path, f"expected an 8-bit colour image, got {_describe(img)}")
    return np.ascontiguousarray(img[..., :3])


def read_depth16(path: str | Path) -> np.ndarray:
    """(H, W) uint16 as stored. Raises BadInputError unless the file is single-channel 16-bit."""
    img = read_any(path)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise bad(path, f"expected a single-channel 16-bit depth image, got {_describe(img)}")
    return img


def read_grey(path: str | Path) -> np.ndarray:
    """(H, W) uint8 or uint16: a single-channel image as stored, or the grey level of a
    3-channel one (thermal cameras' JPEGs store their grey image in three channels; OpenCV's
    luma weights give it back whatever small differences JPEG's chroma left between them).
    Raises BadInputError for a missing, empty, truncated or undecodable file or another type."""
    img = read_any(path)
    if img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.uint8:
        return cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise bad(path, f"expected an 8- or 16-bit grey image, got {_describe(img)}")
    return img


def _describe(img: np.ndarray) -> str:
    channels = 1 if img.ndim == 2 else img.shape[2]
    bits = img.dtype.itemsize * 8
    return f"{bits}-bit {channels}-channel {img.shape[1]}x{img.shape[0]}"
