"""The focal length of an uncalibrated camera, from the first frames of the sequence (docs/design.md section 4).

A phone video has no calibration file, and a field-of-view guess can be a third off. A fundamental matrix ``F``
between two views holds the focal length up to the critical motions: for the right calibration ``K`` the
essential matrix ``E = K^T F K`` has two equal singular values (Mendonca and Cipolla 1999; Hartley and Zisserman,
section 19). So SIFT features of the first frames are matched pair by pair (Lowe's ratio and a mutual check), a
fundamental matrix is fitted to each pair with MAGSAC++, and the focal length (square pixels, the principal point
at the image centre) is the one that makes the essential matrices of all pairs most nearly so: the sum over the
pairs of ``(s1 - s2) / (s1 + s2)``, minimised on a grid of fields of view from 20 to 140 degrees and refined there.
Its uncertainty is the spread of the pairs' own minima. The final bundle adjustment refines it again, over every
frame's tracks (``bundle.intrinsics``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from rrto_slam.backend.bundle import detect, nearest_pairs
from rrto_slam.camera import Intrinsics
from rrto_slam.config import BundleConfig

log = logging.getLogger(__name__)

FOV_RANGE_DEG = (20.0, 140.0)  # the fields of view searched
CALIBRATION_WIDTH = 320  # the frames are read this wide (or native, where narrower): 2 s for 12 frames at 640x480
CALIBRATION_FRAMES = 12  # the first tracked frames searched (pairs 1, 2 and 3 tracked frames apart)


@dataclass
class FocalEstimate:
    focal: float  # pixels, at the size of the images it was found at
    spread: float  # pixels: the median absolute deviation of the pairs' own minima (0 with one pair)
    pairs: int  # image pairs that entered the estimate
    width: int  # the images' width
    height: int

    @property
    def fov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.width / self.focal))

    def camera(self, width: int, height: int) -> Intrinsics:
        """The estimate as a pinhole camera of size ``width`` x ``height`` (principal point at the centre)."""
        f = self.focal * width / self.width
        return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    def summary(self) -> dict:
        return {"focal_px": round(self.focal, 2), "focal_spread_px": round(self.spread, 2),
                "fov_deg": round(self.fov_deg, 2), "pairs": self.pairs, "size": [self.width, self.height]}


def essential_cost(fundamental: np.ndarray, focal: float, cx: float, cy: float) -> float:
    """``(s1 - s2) / (s1 + s2)`` of ``E = K^T F K``'s two largest singular values: 0 where ``focal`` makes ``F``
    an essential matrix."""
    k = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])
    s = np.linalg.svd(k.T @ fundamental @ k, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0] + s[1], 1e-300))


def _fundamental(a, b, min_inliers: int, threshold_px: float) -> tuple[np.ndarray, int] | None:
    (uv_a, des_a), (uv_b, des_b) = a, b
    if len(uv_a) < min_inliers or len(uv_b) < min_inliers:
        return None
    pairs = nearest_pairs(des_a, des_b, 0.8, mutual=True)
    if len(pairs) < min_inliers:
        return None
    pa, pb = uv_a[pairs[:, 0]], uv_b[pairs[:, 1]]
    cv2.setRNGSeed(0)
    try:
        f, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, threshold_px, 0.999, 10000)
    except cv2.error:  # MAGSAC++ finding no model at all
        return None
    if f is None or f.shape != (3, 3) or mask is None:
        return None
    inliers = int(mask.sum())
    if inliers < min_inliers:
        return None
    moved = np.median(np.linalg.norm(pa[mask.ravel() > 0] - pb[mask.ravel() > 0], axis=1))
    if moved < 0.01 * max(np.ptp(uv_a[:, 0]), 1.0):  # a still camera: F is noise
        return None
    return f, inliers


def estimate_focal(images: list[np.ndarray], gaps=(1, 2, 3), max_features: int = 2000, min_inliers: int = 40,
                   threshold_px: float = 1.0) -> FocalEstimate | None:
    """The focal length (pixels at the images' size) that makes the fundamental matrices of the pairs
    ``(i, i + gap)`` of ``images`` most nearly essential; ``None`` where fewer than two pairs give a fundamental
    matrix (too little texture, or a camera that does not move)."""
    h, w = images[0].shape[:2]
    cx, cy = (w - 1) / 2, (h - 1) / 2
    feats = detect(images, BundleConfig(max_features=max_features, root_sift=True))  # the bundle's own features
    found = []
    for gap in gaps:
        for i in range(len(images) - gap):
            res = _fundamental(feats[i], feats[i + gap], min_inliers, threshold_px)
            if res is not None:
                found.append(res)
    if len(found) < 2:
        log.info("self-calibration: %d image pairs with a fundamental matrix (2 needed)", len(found))
        return None
    lo, hi = (0.5 * w / math.tan(math.radians(d) / 2) for d in reversed(FOV_RANGE_DEG))
    grid = np.geomspace(lo, hi, 241)
    per_pair = np.array([[essential_cost(f, g, cx, cy) for g in grid] for f, _ in found])
    weights = np.array([n for _, n in found], np.float64)

    def total(focal: float) -> float:
        return float(sum(wt * essential_cost(f, focal, cx, cy) for (f, _), wt in zip(found, weights)))

    i = int(np.argmin(per_pair.T @ weights))
    focal = _golden(total, grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)])
    own = grid[np.argmin(per_pair, axis=1)]
    spread = float(np.median(np.abs(own - np.median(own))) * 1.4826 / math.sqrt(len(own)))
    est = FocalEstimate(focal, spread, len(found), w, h)
    log.debug("self-calibration: focal length %.1f px (%.1f degree field of view) +- %.1f px from %d image pairs",
             est.focal, est.fov_deg, est.spread, est.pairs)
    return est


def _golden(fn, a: float, b: float, iters: int = 40) -> float:
    """The minimum of ``fn`` on [a, b] by golden-section search."""
    r = (math.sqrt(5) - 1) / 2
    c, d = b - r * (b - a), a + r * (b - a)
    fc, fd = fn(c), fn(d)
    for _ in range(iters):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - r * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + r * (b - a)
            fd = fn(d)
    return 0.5 * (a + b)
