"""Optical flow between consecutive frames of a sequence, its 3-channel encoding, and a disk cache.

Flow is computed from the previous *kept* frame of the same sequence to the current one (the
dataset keeps every n-th frame of the 30 Hz stream, see ``info.frame_steps``), on grey images
at the dataset's resolution. Methods:

* ``brox``: OpenCV's Brox et al. implementation (the paper's choice); it exists only in
  OpenCV's CUDA module, so it is available only where ``cv2.cuda_BroxOpticalFlow`` exists and
  a CUDA device is present.
* ``farneback``: Farneback's polynomial expansion on the CPU, the default there.
* ``dis``: DIS (dense inverse search, preset MEDIUM) on the CPU; three times faster than
  Farneback, but on the hallway and default presets its flow tells walking people from the
  background far worse (``benchmarks/flow_quality.py``; docs/lab/2026-12-24-flow-method.md).
* ``auto``: ``brox`` where available, else ``farneback``. A trained run records the method
  ``auto`` resolved to, and is always used with that one.

Encoding (documented in docs/dataset.md, "Modality inputs"): flow ``(u, v)`` in pixels of the
image is divided by ``max_flow = max_flow_fraction * image width`` and clipped to [-1, 1];
the three uint8 channels are, in this order,

    0: 128 + 127 * u / max_flow      (horizontal motion, 128 = none)
    1: 128 + 127 * v / max_flow      (vertical motion, 128 = none)
    2: 255 * sqrt(u**2 + v**2) / max_flow, clipped to 255   (magnitude)

The first frame of a sequence has no previous frame: it gets zero flow, encoded (128, 128, 0)
everywhere, so the network sees "no motion" rather than an undefined input.

Cache: ``<cache_root>/flow-<settings hash>/<sequence>/<frame stem>-<input hash>.png``, where the
settings hash covers the resolved method, its parameters and the encoding version, and the input
hash covers the bytes of the previous and current RGB files; a regenerated dataset or changed
settings therefore never reads stale flow. Files are written to a temporary name and renamed,
so a killed run never leaves a truncated cache entry.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.core.files import atomic_write_bytes

__all__ = [
    "AUTO_BEFORE_RECORD",
    "FLOW_ENCODING_VERSION",
    "FLOW_METHODS",
    "FlowCache",
    "FlowSettings",
    "atomic_write_png",
    "brox_available",
    "compute_flow",
    "encode_flow",
    "resolve_flow_method",
    "zero_flow_image",
]

FLOW_METHODS = ("auto", "dis", "farneback", "brox")
# What ``auto`` resolved to on a CPU before runs and model manifests recorded the resolved
# method: a run or manifest that still says ``auto`` was made with it, whatever auto means now.
AUTO_BEFORE_RECORD = "dis"
# Bump when the encoding or the way flow is computed changes: it is part of the cache key.
FLOW_ENCODING_VERSION = 1


def brox_available() -> bool:
    """True where OpenCV was built with CUDA optical flow and a CUDA device is visible."""
    cuda = getattr(cv2, "cuda", None)
    if cuda is None or not hasattr(cv2, "cuda_BroxOpticalFlow"):
        return False
    try:
        return cuda.getCudaEnabledDeviceCount() > 0
    except cv2.error:
        return False


def resolve_flow_method(method: str) -> str:
    """``auto`` -> ``brox`` or ``dis``; checks that the named method can run here."""
    if method not in FLOW_METHODS:
        raise AdafuseError(
            f"unknown --flow-method {method!r}; choose one of {', '.join(FLOW_METHODS)}"
        )
    if method == "auto":
        return "brox" if brox_available() else "farneback"
    if method == "brox" and not brox_available():
        raise AdafuseError(
            "--flow-method brox needs OpenCV's CUDA module (cv2.cuda_BroxOpticalFlow) and a CUDA "
            "device, which this installation lacks; use farneback or dis"
        )
    return method


@dataclass(frozen=True)
class FlowSettings:
    """How flow images are made.

    Args:
        method: one of `FLOW_METHODS` (``auto`` is resolved by `resolved`).
        max_flow_fraction: flow of this fraction of the image width saturates the encoding
            (0.1: 32 px at 320 wide); the dataset's kept frames are 1/6-1/2 s apart.
    """

    method: str = "auto"
    max_flow_fraction: float = 0.1

    def resolved(self) -> FlowSettings:
        if not 0 < self.max_flow_fraction <= 1:
            raise AdafuseError(
                f"flow max_flow_fraction must be in (0, 1], got {self.max_flow_fraction}"
            )
        return FlowSettings(resolve_flow_method(self.method), float(self.max_flow_fraction))

    def digest(self) -> str:
        """Short hash of the resolved settings and the encoding version (the cache folder)."""
        payload = json.dumps({**asdict(self.resolved()), "version": FLOW_ENCODING_VERSION},
                             sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:12]


def compute_flow(previous_bgr: np.ndarray, current_bgr: np.ndarray, method: str) -> np.ndarray:
    """Dense flow (H, W, 2) float32 ``(u, v)`` in pixels, OpenCV's convention: the content at
    ``(x, y)`` of the previous frame is at ``(x + u, y + v)`` of the current one. Inputs are
    (H, W, 3) uint8 BGR of the same size; ``method`` is a resolved name (not ``auto``)."""
    if previous_bgr.shape != current_bgr.shape:
        raise ValueError(
            f"frames differ in size: {previous_bgr.shape} vs {current_bgr.shape}"
        )
    prev = cv2.cvtColor(previous_bgr, cv2.COLOR_BGR2GRAY)
    curr = cv2.cvtColor(current_bgr, cv2.COLOR_BGR2GRAY)
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        flow = dis.calc(prev, curr, None)
    elif method == "farneback":
        flow = cv2.calcOpticalFlowFarneback(prev, curr, None, pyr_scale=0.5, levels=4,
                                            winsize=15, iterations=3, poly_n=5,
                                            poly_sigma=1.2, flags=0)
    elif method == "brox":  # pragma: no cover - needs OpenCV built with CUDA
        brox = cv2.cuda_BroxOpticalFlow.create(0.197, 50.0, 0.8, 10, 77, 10)
        g_prev = cv2.cuda_GpuMat(prev.astype(np.float32) / 255.0)
        g_curr = cv2.cuda_GpuMat(curr.astype(np.float32) / 255.0)
        flow = brox.calc(g_prev, g_curr, None).download()
    else:
        raise ValueError(f"not a resolved flow method: {method!r}")
    return np.ascontiguousarray(flow, dtype=np.float32)


def encode_flow(flow: np.ndarray, max_flow: float) -> np.ndarray:
    """(H, W, 2) float flow in pixels -> (H, W, 3) uint8 ``(u, v, magnitude)`` (module doc)."""
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
    norm = flow.astype(np.float32) / float(max_flow)
    uv = 128.0 + 127.0 * np.clip(norm, -1.0, 1.0)
    mag = 255.0 * np.clip(np.sqrt((norm**2).sum(axis=2)), 0.0, 1.0)
    out = np.concatenate((uv, mag[..., None]), axis=2)
    return (out + 0.5).astype(np.uint8)


def zero_flow_image(height: int, width: int) -> np.ndarray:
    """The encoded flow of a sequence's first frame: (H, W, 3) uint8, all (128, 128, 0)."""
    return encode_flow(np.zeros((height, width, 2), np.float32), 1.0)


def _read_bgr(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise AdafuseError(f"{path}: missing or unreadable RGB image (needed for optical flow)")
    return img


def _file_digest(*paths: Path) -> str:
    h = hashlib.blake2b(digest_size=8)
    for p in paths:
        try:
            h.update(p.read_bytes())
        except OSError as exc:
            raise AdafuseError(f"{p}: cannot read ({exc.strerror})") from None
        h.update(b"\0")
    return h.hexdigest()


def atomic_write_png(path: Path, image: np.ndarray) -> None:
    """Write a PNG atomically (`atomic_write_bytes`, not flushed to disk: a cache)."""
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise AdafuseError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes(), fsync=False)


class FlowCache:
    """Encoded flow images, computed once per (previous, current) frame pair and settings.

    Args:
        cache_root: folder under which ``flow-<settings hash>/`` is created (normally
            ``DATA_DIR/cache``).
        settings: flow settings; ``auto`` is resolved once here.

    Attributes ``computed`` and ``hits`` count cache misses and hits in this process (the tests
    use them; data-loader worker processes keep their own counts).
    """

    def __init__(self, *, cache_root: Path, settings: FlowSettings) -> None:
        self.settings = settings.resolved()
        self.folder = Path(cache_root) / f"flow-{self.settings.digest()}"
        self.computed = 0
        self.hits = 0

    def encoded(self, *, current: Path, previous: Path | None, sequence: str) -> np.ndarray:
        """(H, W, 3) uint8 encoded flow from ``previous`` to ``current`` (RGB image files);
        ``previous=None`` (first frame of a sequence) gives `zero_flow_image`."""
        if previous is None:
            img = cv2.imread(str(current), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise AdafuseError(f"{current}: missing or unreadable RGB image")
            return zero_flow_image(img.shape[0], img.shape[1])
        key = _file_digest(previous, current)
        path = self.folder / sequence / f"{current.stem}-{key}.png"
        if path.is_file():
            cached = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if cached is not None:
                self.hits += 1
                return cached
        prev, curr = _read_bgr(previous), _read_bgr(current)
        flow = compute_flow(prev, curr, self.settings.method)
        encoded = encode_flow(flow, self.settings.max_flow_fraction * curr.shape[1])
        atomic_write_png(path, encoded)
        self.computed += 1
        return encoded
