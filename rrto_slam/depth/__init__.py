"""Depth maps: validity, hole filling, and (later) the depth sources of docs/design.md section 4."""

from __future__ import annotations

import cv2
import numpy as np

from rrto_slam.data.sources import INVALID_DEPTH


def valid_mask(depth: np.ndarray, min_depth: float = 1e-3, max_depth: float = 1e4) -> np.ndarray:
    """Pixels with a usable measurement: finite and within (min_depth, max_depth) metres."""
    return np.isfinite(depth) & (depth > min_depth) & (depth < max_depth) & (depth != INVALID_DEPTH)


def fill_invalid(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Copy of ``depth`` (H, W) with every invalid pixel set to its nearest valid pixel's depth.

    Raises ValueError when no pixel is valid.
    """
    valid = valid_mask(depth) if valid is None else valid
    if valid.all():
        return depth.copy()
    if not valid.any():
        raise ValueError("depth map has no valid pixel")
    # distanceTransform labels every pixel with its nearest zero pixel: make the valid pixels the zeros.
    _, labels = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    ys, xs = np.nonzero(valid)
    lut = np.zeros(labels.max() + 1, dtype=np.float32)
    lut[labels[ys, xs]] = depth[ys, xs]
    return lut[labels]
