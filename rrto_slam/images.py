"""Image helpers every stage shares: the one 8-bit quantisation (writers, feature detectors, optical flow)."""

from __future__ import annotations

import numpy as np


def rgb_to_u8(rgb: np.ndarray) -> np.ndarray:
    """An image in [0, 1] as 8 bits, rounded (the one quantisation every writer and feature detector uses)."""
    return (np.clip(np.asarray(rgb), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def gray_u8(rgb: np.ndarray) -> np.ndarray:
    """An (H, W, 3) RGB frame in [0, 1] as 8-bit grey, for OpenCV's detectors and optical flow."""
    import cv2

    return cv2.cvtColor(rgb_to_u8(rgb), cv2.COLOR_RGB2GRAY)
