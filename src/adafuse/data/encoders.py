"""Turning raw sensor images into the 3-channel images the experts and the viewers use."""

from __future__ import annotations

import cv2
import numpy as np

DEPTH_NEAR_M = 0.5
DEPTH_FAR_M = 8.0
# 16-bit raw thermal: the grey levels between these percentiles of the frame's counts are
# stretched to 0..255 (`thermal_to_8bit`).
THERMAL_LOW_PERCENTILE = 1.0
THERMAL_HIGH_PERCENTILE = 99.0


def depth_to_jet(depth_mm: np.ndarray, near_m: float = DEPTH_NEAR_M,
                 far_m: float = DEPTH_FAR_M) -> np.ndarray:
    """(H, W) uint16 millimetres -> (H, W, 3) uint8 RGB jet colours over a fixed metric range.

    A fixed range (not each image's own maximum, as the original release did) keeps a given
    distance the same colour in every frame. Missing depth (0) is black, which jet never
    produces, so "no reading" stays distinguishable from "near" (dark blue).
    """
    if depth_mm.ndim != 2:
        raise ValueError(f"depth must be a 2-D array, got shape {depth_mm.shape}")
    metres = depth_mm.astype(np.float32) / 1000.0
    scaled = np.clip((metres - near_m) / (far_m - near_m), 0.0, 1.0)
    bgr = cv2.applyColorMap((scaled * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_JET)
    rgb = bgr[..., ::-1].copy()
    rgb[depth_mm == 0] = 0
    return rgb


def thermal_to_8bit(thermal: np.ndarray,
                    low_percentile: float = THERMAL_LOW_PERCENTILE,
                    high_percentile: float = THERMAL_HIGH_PERCENTILE) -> np.ndarray:
    """(H, W) uint8 or uint16 LWIR image -> (H, W) uint8 grey, warm = bright.

    8-bit images (KAIST's and LLVIP's JPEGs: the camera's own automatic gain control has
    already mapped its counts to grey levels) are returned unchanged. 16-bit raw counts have no
    fixed meaning across cameras (the count of a given temperature depends on the sensor, its
    own temperature and its calibration), so each frame is stretched as a camera's AGC does:
    the counts at the frame's ``low_percentile`` and ``high_percentile`` go to 0 and 255,
    linearly in between, clipped outside; the percentiles rather than the extremes so that a
    few dead or saturated pixels (or the sun) do not flatten the scene. A frame whose two
    percentiles are equal (a uniform scene, a lens cap) is mid grey (128) rather than noise
    stretched to full scale.
    """
    if thermal.ndim != 2:
        raise ValueError(f"thermal must be a 2-D array, got shape {thermal.shape}")
    if thermal.dtype == np.uint8:
        return thermal
    if thermal.dtype != np.uint16:
        raise ValueError(f"thermal must be uint8 or uint16, got {thermal.dtype}")
    lo, hi = np.percentile(thermal, (low_percentile, high_percentile))
    if hi <= lo:
        return np.full(thermal.shape, 128, np.uint8)
    scaled = (thermal.astype(np.float32) - np.float32(lo)) * np.float32(255.0 / (hi - lo))
    return (np.clip(scaled, 0.0, 255.0) + 0.5).astype(np.uint8)
