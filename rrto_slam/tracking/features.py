"""A wide-basin start for the photometric solve: sparse features and PnP (docs/design.md section 1, step 2).

The photometric solve converges from a start within its basin, a few degrees of turn at the coarsest level; a
hand-held camera turns by up to 20 degrees between frames at stride 5. Sparse features do not depend on that
basin: ORB keypoints of frame k are matched to those of the reference frame k-1, the reference's matched keypoints
are lifted to 3D by its depth (its camera coordinates, where the local model lives), and PnP with RANSAC gives
``Delta_{k-1->k}`` directly. The tracker tries it as one more start beside the motion prior / identity and keeps it
only when its colour fit at the coarsest level is better; the photometric solve then refines whichever won.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import FeatureConfig
from rrto_slam.images import gray_u8


@dataclass
class FeatureEstimate:
    """``delta`` (4, 4): ``Delta_{ref->k}`` from PnP; how many matches were lifted to 3D and how many RANSAC kept;
    the inliers' 3D points (reference camera coordinates) and their keypoints in frame k."""

    delta: np.ndarray
    matches: int
    inliers: int
    points: np.ndarray
    uv: np.ndarray

    def agreement(self, delta: np.ndarray, camera: Intrinsics, sigma_px: float) -> float:
        """How well ``delta`` (another estimate of the transition) explains the matches, against how well the PnP
        pose does: the inliers' mean score ``exp(-e^2 / (2 sigma^2))`` of their reprojection errors ``e`` (pixels)
        under ``delta``, over the same under PnP's pose, at most 1. Near 1 where ``delta`` explains the matches as
        PnP does; it falls as the errors outgrow the keypoints' own noise (``sigma_px``), so it grades sub-degree
        and sub-centimetre errors too, and it is near 0 for a solve that found another motion."""
        best = self._score(self.delta, camera, sigma_px)
        return min(1.0, self._score(delta, camera, sigma_px) / best) if best > 0 else 0.0

    def _score(self, delta: np.ndarray, camera: Intrinsics, sigma_px: float) -> float:
        """Mean over the inliers of ``exp(-e^2 / (2 sigma^2))``, ``e`` the reprojection error under ``delta``; a
        point that ``delta`` puts behind the camera scores 0."""
        d = np.asarray(delta, np.float64)
        p = self.points @ d[:3, :3].T + d[:3, 3]
        ahead = p[:, 2] > 1e-9
        p[~ahead, 2] = 1.0  # behind the camera: projected anywhere, scored 0 below
        uv = camera.project(torch.from_numpy(p)).numpy()
        err2 = np.sum((uv - self.uv) ** 2, axis=1)
        return float(np.mean(np.where(ahead, np.exp(-0.5 * err2 / sigma_px**2), 0.0)))


def feature_delta(ref_rgb: np.ndarray, ref_depth: np.ndarray, rgb: np.ndarray, camera: Intrinsics,
                  cfg: FeatureConfig | None = None) -> FeatureEstimate | None:
    """``Delta_{ref->k}`` for image ``rgb`` from the reference frame's image and depth (H, W; 0 = invalid), or
    ``None`` where too few matches with depth agree on one pose. ``cfg``: the ``features`` settings (defaults)."""
    cfg = cfg or FeatureConfig()
    patch = round(camera.pixels_of_width(cfg.patch, cfg.px_width))  # both stated for a ``px_width``-wide image
    ransac_px = camera.pixels_of_width(cfg.ransac_px, cfg.px_width)
    orb = cv2.ORB_create(nfeatures=cfg.max_features, edgeThreshold=patch // 2 + 1, patchSize=patch,
                         fastThreshold=cfg.fast_threshold)
    kp_ref, des_ref = orb.detectAndCompute(gray_u8(ref_rgb), None)
    kp, des = orb.detectAndCompute(gray_u8(rgb), None)
    if des_ref is None or des is None or len(kp_ref) < 2 or len(kp) < 2:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des_ref, des, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < cfg.ratio * p[1].distance]
    if len(good) < cfg.min_inliers:
        return None
    uv_ref = np.array([kp_ref[m.queryIdx].pt for m in good], np.float64)
    uv = np.array([kp[m.trainIdx].pt for m in good], np.float64)
    h, w = ref_depth.shape
    cols = np.clip(np.rint(uv_ref[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.rint(uv_ref[:, 1]).astype(int), 0, h - 1)
    z = np.asarray(ref_depth, np.float64)[rows, cols]
    lifted = np.isfinite(z) & (z > 0)
    if lifted.sum() < cfg.min_inliers:
        return None
    z, uv_ref, uv = z[lifted], uv_ref[lifted], uv[lifted]
    points = camera.unproject(torch.from_numpy(uv_ref), torch.from_numpy(z)).numpy()
    cv2.setRNGSeed(0)  # RANSAC's samples: the same pose for the same frames
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(points, uv, camera.K, None, reprojectionError=ransac_px,
                                                 iterationsCount=300, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < cfg.min_inliers:
        return None
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(points[idx], uv[idx], camera.K, None, rvec, tvec)
    delta = np.eye(4)
    delta[:3, :3] = cv2.Rodrigues(rvec)[0]
    delta[:3, 3] = tvec[:, 0]
    if not np.isfinite(delta).all():
        return None
    return FeatureEstimate(delta, int(lifted.sum()), int(len(idx)), points[idx], uv[idx])
