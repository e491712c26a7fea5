"""Boxes and images under the conversions' resizing, clipping and 90-degree rotations.

Coordinates: pixels, x to the right, y down, origin at the top-left corner of the top-left
pixel. A box is ``(x1, y1, x2, y2)`` of its edges, no "+1" convention: a box covering pixel
columns x .. x + w - 1 is ``(x, ., x + w, .)``, the project's COCO ``[x, y, w, h]`` with
``w = x2 - x1`` (docs/dataset.md). Image sizes are ``(width, height)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError

__all__ = [
    "ROTATIONS",
    "Box",
    "box_distance_m",
    "clip_box",
    "parse_size",
    "resize_image",
    "rotate_box",
    "rotate_image",
    "rotated_size",
    "scale_box",
    "xywh_to_xyxy",
    "xyxy_to_xywh",
]

Box = tuple[float, float, float, float]
ROTATIONS = ("none", "cw", "ccw")


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"960x540"`` -> ``(960, 540)`` (width, height); AdafuseError naming ``option``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise AdafuseError(f"{option} must look like 960x540, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise AdafuseError(f"{option} must be positive, got {text!r}")
    return w, h


def xywh_to_xyxy(box: tuple[float, float, float, float]) -> Box:
    x, y, w, h = box
    return (x, y, x + w, y + h)


def xyxy_to_xywh(box: Box) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = box
    return (x1, y1, x2 - x1, y2 - y1)


def scale_box(box: Box, sx: float, sy: float) -> Box:
    """Box of an image resized by ``sx`` horizontally and ``sy`` vertically (edges scale, so
    1920x1080 -> 960x540 halves every coordinate)."""
    x1, y1, x2, y2 = box
    return (x1 * sx, y1 * sy, x2 * sx, y2 * sy)


def clip_box(box: Box, width: int, height: int) -> Box | None:
    """The part of ``box`` inside a ``width`` x ``height`` image, or None if nothing is."""
    x1, y1, x2, y2 = box
    x1, x2 = max(0.0, float(x1)), min(float(width), float(x2))
    y1, y2 = max(0.0, float(y1)), min(float(height), float(y2))
    if x2 <= x1 or y2 <= y1:
        return None
    return (x1, y1, x2, y2)


def rotated_size(width: int, height: int, direction: str) -> tuple[int, int]:
    """(width, height) after `rotate_image`."""
    return (width, height) if direction == "none" else (height, width)


def rotate_image(img: np.ndarray, direction: str) -> np.ndarray:
    """Rotate by 90 degrees: ``cw`` clockwise (the top row becomes the right column), ``ccw``
    counter-clockwise, ``none`` unchanged. Works for (H, W) and (H, W, C) arrays."""
    if direction == "none":
        return img
    if direction == "cw":
        return cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
    if direction == "ccw":
        return cv2.rotate(img, cv2.ROTATE_90_COUNTERCLOCKWISE)
    raise ValueError(f"unknown rotation {direction!r}; choose one of {', '.join(ROTATIONS)}")


def rotate_box(box: Box, width: int, height: int, direction: str) -> Box:
    """The box in the image `rotate_image` makes from a ``width`` x ``height`` image.

    Clockwise, the point (x, y) goes to (height - y, x); counter-clockwise to (y, width - x).
    """
    x1, y1, x2, y2 = box
    if direction == "none":
        return box
    if direction == "cw":
        return (height - y2, x1, height - y1, x2)
    if direction == "ccw":
        return (y1, width - x2, y2, width - x1)
    raise ValueError(f"unknown rotation {direction!r}; choose one of {', '.join(ROTATIONS)}")


def resize_image(img: np.ndarray, size: tuple[int, int], *, nearest: bool) -> np.ndarray:
    """Resize to ``size`` = (width, height). ``nearest``: keep stored values (depth: averaging
    would blend readings with the 0 of missing ones); else area averaging when shrinking,
    bilinear when enlarging."""
    h, w = img.shape[:2]
    if (w, h) == tuple(size):
        return img
    shrink = cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR
    interp = cv2.INTER_NEAREST if nearest else shrink
    return cv2.resize(img, tuple(size), interpolation=interp)


def box_distance_m(depth_mm: np.ndarray, box: Box) -> float:
    """An estimate of a person's distance: the median of the valid (non-zero) depth readings
    of the torso part of the box (the middle half of its width, 20-60% of its height, where
    the body rather than the background between the legs fills the box), in metres; 0.0 where
    there is no valid reading (unknown, as the loader reads a missing value).

    Args:
        depth_mm: (H, W) uint16 millimetres, 0 = no reading.
        box: (x1, y1, x2, y2) pixels of ``depth_mm``.
    """
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    h_img, w_img = depth_mm.shape[:2]
    c1 = int(np.clip(np.floor(x1 + 0.25 * w), 0, w_img))
    c2 = int(np.clip(np.ceil(x2 - 0.25 * w), 0, w_img))
    r1 = int(np.clip(np.floor(y1 + 0.2 * h), 0, h_img))
    r2 = int(np.clip(np.ceil(y1 + 0.6 * h), 0, h_img))
    patch = depth_mm[r1:r2, c1:c2]
    valid = patch[patch > 0]
    if valid.size == 0:
        return 0.0
    return float(np.median(valid)) / 1000.0
