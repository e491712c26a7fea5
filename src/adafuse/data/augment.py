"""Training-time augmentation of encoded frames: horizontal flips and colour jitter.

Why: with two training sequences the RGB expert learns the training worlds' wall and clothing
colours instead of people (default preset, 2000 steps: AP@0.6 11.7 on train frames, 1.7 on the
test sequence; the depth expert, whose colours encode metres, 12.8 and 15.7). Jittering hue,
saturation, brightness and contrast takes that shortcut away; flips double the poses.

What is changed depends on what the channels mean (`adafuse.data.modalities.Modality`):

* camera colour groups (``camera_groups``, BGR) get the colour jitter; jet depth and flow do
  not (their colours are measurements, not appearance);
* on a flip every channel is mirrored, and channels that encode horizontal motion
  (``horizontal_motion_channels``, flow's u: ``128 + 127 * u / max_flow``) are negated
  (``256 - value``), so mirrored flow still describes the mirrored motion.

Draws come from a ``numpy.random.Generator`` the caller seeds (the trainers: from the run seed,
the step and the image's place in the batch), so a resumed run sees the same augmented images.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TrainAugmentation", "flip_horizontal", "jitter_colour"]


@dataclass(frozen=True)
class TrainAugmentation:
    """How much to augment. A field of 0 turns that part off.

    Attributes:
        flip_probability: chance of a horizontal flip per image.
        hue_degrees: hue shifted by a uniform draw in [-hue_degrees, hue_degrees].
        saturation, brightness, contrast: each multiplied by a uniform draw in
            [1 - value, 1 + value] (contrast around the image's mean grey level).
    """

    flip_probability: float = 0.5
    hue_degrees: float = 20.0
    saturation: float = 0.3
    brightness: float = 0.25
    contrast: float = 0.25

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ValueError(f"flip_probability must be in [0, 1], got {self.flip_probability}")
        if not 0.0 <= self.hue_degrees <= 180.0:
            raise ValueError(f"hue_degrees must be in [0, 180], got {self.hue_degrees}")
        for name in ("saturation", "brightness", "contrast"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value}")

    @property
    def changes_colour(self) -> bool:
        return any((self.hue_degrees, self.saturation, self.brightness, self.contrast))

    def __call__(
        self,
        pixels: np.ndarray,
        boxes: np.ndarray,
        rng: np.random.Generator,
        *,
        camera_groups: Sequence[int] = (),
        horizontal_motion_channels: Sequence[int] = (),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Augment one frame.

        Args:
            pixels: (H, W, C) uint8 encoded image.
            boxes: (M, 4) float ``(x1, y1, x2, y2)`` pixels of ``pixels``.
            rng: the source of every draw.
            camera_groups: first channels of the 3-channel BGR camera groups.
            horizontal_motion_channels: channels encoding horizontal motion around 128.

        Returns (pixels, boxes), new arrays of the same shapes and dtypes. The draws made do not
        depend on the image, so equal seeds give equal transformations.
        """
        # Draw everything up front, in a fixed order, whatever is applied.
        flip = rng.random() < self.flip_probability
        factors = rng.uniform(-1.0, 1.0, size=4) * np.array(
            [self.hue_degrees, self.saturation, self.brightness, self.contrast])
        out = pixels.copy()
        if self.changes_colour:
            for c in camera_groups:
                out[..., c : c + 3] = jitter_colour(
                    np.ascontiguousarray(out[..., c : c + 3]), hue_shift_degrees=factors[0],
                    saturation_factor=1.0 + factors[1], brightness_factor=1.0 + factors[2],
                    contrast_factor=1.0 + factors[3])
        boxes = np.array(boxes, dtype=np.float32, copy=True).reshape(-1, 4)
        if flip:
            out, boxes = flip_horizontal(out, boxes,
                                         horizontal_motion_channels=horizontal_motion_channels)
        return out, boxes


def jitter_colour(
    bgr: np.ndarray,
    *,
    hue_shift_degrees: float = 0.0,
    saturation_factor: float = 1.0,
    brightness_factor: float = 1.0,
    contrast_factor: float = 1.0,
) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> the same with hue rotated, saturation and brightness scaled and
    contrast scaled around the mean grey level; all factors 1 (and shift 0) return the input
    unchanged."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 3) uint8 BGR, got {bgr.dtype} {bgr.shape}")
    if (hue_shift_degrees, saturation_factor, brightness_factor, contrast_factor) == (
            0.0, 1.0, 1.0, 1.0):
        return bgr.copy()
    img = bgr.astype(np.float32) / 255.0
    if hue_shift_degrees or saturation_factor != 1.0:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)  # float input: H in degrees, S, V in [0, 1]
        hsv[..., 0] = np.mod(hsv[..., 0] + hue_shift_degrees, 360.0)
        hsv[..., 1] = np.clip(hsv[..., 1] * saturation_factor, 0.0, 1.0)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    img *= brightness_factor
    if contrast_factor != 1.0:
        grey = float(cv2.cvtColor(np.clip(img, 0.0, 1.0), cv2.COLOR_BGR2GRAY).mean())
        img = (img - grey) * contrast_factor + grey
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def flip_horizontal(
    pixels: np.ndarray, boxes: np.ndarray, *, horizontal_motion_channels: Sequence[int] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """Mirror (H, W, C) ``pixels`` left-right and (M, 4) ``(x1, y1, x2, y2)`` ``boxes`` with
    them (x -> W - x, no "+1": box edges lie between pixels); negate the horizontal-motion
    channels (``v -> 256 - v``, clipped to 255, so 128 = no motion stays 128)."""
    width = pixels.shape[1]
    out = np.ascontiguousarray(pixels[:, ::-1])
    for c in horizontal_motion_channels:
        out[..., c] = np.minimum(256 - out[..., c].astype(np.int16), 255).astype(np.uint8)
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    flipped = boxes.copy()
    flipped[:, 0] = width - boxes[:, 2]
    flipped[:, 2] = width - boxes[:, 0]
    return out, flipped
