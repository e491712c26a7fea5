"""Image messages decoded to arrays (rosbags' message objects in, numpy arrays out):

* colour: ``sensor_msgs/msg/Image`` in ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` or ``mono8``
  (rows of ``step`` bytes, padding dropped), or ``sensor_msgs/msg/CompressedImage`` (JPEG or
  PNG, decoded by OpenCV); every frame becomes (H, W, 3) uint8 BGR, OpenCV's order;
* depth: ``Image`` in ``16UC1`` (or ``mono16``: millimetres, 0 = no reading) or ``32FC1``
  (metres; NaN, infinities, values <= 0 and beyond 65.535 m = no reading), or a
  ``CompressedImage`` of ROS's ``compressed_depth_image_transport`` (``compressedDepth``: a
  12-byte header, then a 16-bit PNG of millimetres for 16UC1 or of quantised inverse depth
  for 32FC1, ``depth = A / (q - B)``, q = 0 no reading); every frame becomes (H, W) uint16
  millimetres, 0 = no reading, as the dataset's depth PNGs.

Also which sensor an encoding is (`sensor_of_encoding`) and why a topic's encoding cannot be
read as a sensor (`encoding_problem`), for the topic choice and the checks.
"""

from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.data.real.problems import quiet_opencv

__all__ = ["COLOR_ENCODINGS", "DEPTH_ENCODINGS", "decode_color", "decode_depth",
           "encoding_of", "encoding_problem", "metres_to_mm", "sensor_of_encoding"]

# encoding -> (channels, OpenCV conversion to BGR or None)
COLOR_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, cv2.COLOR_RGB2BGR), "bgr8": (3, None), "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR), "mono8": (1, cv2.COLOR_GRAY2BGR)}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_COMPRESSED_DEPTH_HEADER = 12  # int32 format, float32 depthQuantA, float32 depthQuantB
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _compressed_kind(fmt: str) -> str:
    """``depth``, ``color`` or ``unsupported`` from a CompressedImage's ``format``."""
    f = fmt.lower()
    if "compresseddepth" in f:
        return "depth" if "rvl" not in f else "unsupported"
    if any(k in f for k in ("jpeg", "jpg", "png")) or not f.strip():
        return "color"
    return "unsupported"


def encoding_of(msg: Any) -> str:
    """The encoding an image message declares: ``Image.encoding`` or ``CompressedImage.format``
    (prefixed ``compressed: ``)."""
    return f"compressed: {msg.format}" if hasattr(msg, "format") else str(msg.encoding)


def sensor_of_encoding(msg: Any) -> str | None:
    """``rgb`` or ``depth`` for an encoding this module decodes as that sensor, else None."""
    if hasattr(msg, "format"):
        kind = _compressed_kind(str(msg.format))
        return {"color": "rgb", "depth": "depth"}.get(kind)
    if msg.encoding in COLOR_ENCODINGS:
        return "rgb"
    if msg.encoding in DEPTH_ENCODINGS:
        return "depth"
    return None


def _pixels(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """(H, W[, C]) view of a raw Image's data: rows of ``step`` bytes, padding dropped."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, np.uint8)
    if step < row or data.size < step * h:
        raise AdafuseError(f"{where}: {w}x{h} {msg.encoding} needs {row} bytes a row and "
                           f"{step * h} in all, the message has step {step} and {data.size} "
                           "bytes")
    rows = data[:step * h].reshape(h, step)[:, :row]
    order = ">" if msg.is_bigendian else "<"
    img = np.ascontiguousarray(rows).view(dtype.newbyteorder(order))
    img = img.reshape((h, w, channels) if channels > 1 else (h, w))
    return img.astype(dtype.newbyteorder("="), copy=False)


def decode_color(msg: Any, *, where: str) -> np.ndarray:
    """(H, W, 3) uint8 BGR from a colour Image or CompressedImage message; AdafuseError
    naming ``where`` (bag, topic, message) for an unsupported encoding or undecodable data."""
    if hasattr(msg, "format"):
        if _compressed_kind(str(msg.format)) != "color":
            raise AdafuseError(f"{where}: unsupported compressed colour format "
                               f"{msg.format!r} (JPEG or PNG)")
        with quiet_opencv():
            img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise AdafuseError(f"{where}: the compressed image ({msg.format}) cannot be "
                               "decoded")
        return img
    if msg.encoding not in COLOR_ENCODINGS:
        raise AdafuseError(f"{where}: unsupported colour encoding {msg.encoding!r} (supported: "
                           f"{', '.join(COLOR_ENCODINGS)})")
    channels, conversion = COLOR_ENCODINGS[msg.encoding]
    img = _pixels(msg, np.dtype(np.uint8), channels, where)
    return np.ascontiguousarray(img) if conversion is None else cv2.cvtColor(img, conversion)


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 millimetres; NaN, infinities, <= 0 and values beyond
    65.535 m (what 16 bits of millimetres hold) become 0, no reading."""
    mm = np.asarray(depth_m, np.float64) * 1000.0
    valid = np.isfinite(mm) & (mm > 0) & (mm <= 65535.0)
    return np.where(valid, np.rint(np.where(valid, mm, 0.0)), 0).astype(np.uint16)


def decode_depth(msg: Any, *, where: str) -> np.ndarray:
    """(H, W) uint16 millimetres (0 = no reading) from a depth Image (16UC1 / mono16 mm,
    32FC1 m) or a compressedDepth CompressedImage; AdafuseError naming ``where``."""
    if hasattr(msg, "format"):
        return _decode_compressed_depth(msg, where)
    if msg.encoding in ("16UC1", "mono16"):
        return np.ascontiguousarray(_pixels(msg, np.dtype(np.uint16), 1, where))
    if msg.encoding == "32FC1":
        return metres_to_mm(_pixels(msg, np.dtype(np.float32), 1, where))
    raise AdafuseError(f"{where}: unsupported depth encoding {msg.encoding!r} (supported: "
                       f"{', '.join(DEPTH_ENCODINGS)}, compressedDepth PNG)")


def _decode_compressed_depth(msg: Any, where: str) -> np.ndarray:
    fmt = str(msg.format)
    if _compressed_kind(fmt) != "depth":
        raise AdafuseError(f"{where}: unsupported compressed depth format {fmt!r} "
                           "(compressedDepth PNG of 16UC1 or 32FC1)")
    data = np.asarray(msg.data, np.uint8).tobytes()
    start = data.find(_PNG_SIGNATURE)
    if start < 0:
        raise AdafuseError(f"{where}: compressedDepth message without a PNG ({fmt})")
    with quiet_opencv():
        q = cv2.imdecode(np.frombuffer(data[start:], np.uint8), cv2.IMREAD_UNCHANGED)
    if q is None or q.ndim != 2 or q.dtype != np.uint16:
        raise AdafuseError(f"{where}: the compressedDepth PNG cannot be decoded as 16-bit "
                           "single-channel")
    if fmt.split(";")[0].strip().upper() != "32FC1":
        return q  # 16UC1: the PNG holds the millimetres themselves
    if start < _COMPRESSED_DEPTH_HEADER:
        raise AdafuseError(f"{where}: 32FC1 compressedDepth without its quantisation header")
    _, quant_a, quant_b = struct.unpack("<iff", data[start - _COMPRESSED_DEPTH_HEADER:start])
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.where(q > 0, quant_a / (q.astype(np.float64) - quant_b), np.nan)
    return metres_to_mm(metres)


def encoding_problem(encoding: str, sensor: str) -> str | None:
    """Why a topic's encoding cannot be read as ``sensor``, or None."""
    if encoding.startswith("compressed: "):
        kind = _compressed_kind(encoding[len("compressed: "):])
        if kind == ("color" if sensor == "rgb" else "depth"):
            return None
        return (f"unsupported {'colour' if sensor == 'rgb' else 'depth'} format "
                f"{encoding[len('compressed: '):]!r} (" + (
                    "JPEG or PNG" if sensor == "rgb" else "compressedDepth PNG") + ")")
    supported = tuple(COLOR_ENCODINGS) if sensor == "rgb" else DEPTH_ENCODINGS
    if encoding in supported:
        return None
    return (f"unsupported {'colour' if sensor == 'rgb' else 'depth'} encoding {encoding!r} "
            f"(supported: {', '.join(supported)})")
