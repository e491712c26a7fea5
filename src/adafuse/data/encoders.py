"""Turning raw sensor images into the 3-channel images the experts and the viewers use."""

from __future__ import annotations

import cv2
import numpy as np

DEPTH_NEAR_M = 0.5
DEPTH_FAR_M = 8.0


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
