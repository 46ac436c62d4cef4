"""Trajectory metrics against a reference (DESIGN section 6)."""

from __future__ import annotations

import numpy as np

from rrto_slam.geometry import umeyama


def align_positions(est: np.ndarray, ref: np.ndarray, mode: str = "sim3") -> np.ndarray:
    """``est`` (N, 3) positions aligned to ``ref`` (N, 3) by Umeyama: 'sim3', 'se3' or 'none'."""
    if mode == "none":
        return est
    s, r, t = umeyama(est, ref, with_scale=(mode == "sim3"))
    return s * est @ r.T + t


def ate_rmse(est_c2w: np.ndarray, ref_c2w: np.ndarray, align: str = "sim3") -> float:
    """Absolute trajectory error (RMSE of camera-centre distances, metres) after alignment, evo's convention.

    Args: camera-to-world poses (N, 4, 4) of matched frames.
    """
    est, ref = np.asarray(est_c2w)[:, :3, 3], np.asarray(ref_c2w)[:, :3, 3]
    if len(est) < 3:
        raise ValueError("ATE needs at least 3 matched poses")
    diff = align_positions(est, ref, align) - ref
    return float(np.sqrt((diff**2).sum(1).mean()))


def path_length(c2w: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(c2w)[:, :3, 3], axis=0), axis=1).sum())
