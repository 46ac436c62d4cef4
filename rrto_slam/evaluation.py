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


def rpe_rmse(est_c2w: np.ndarray, ref_c2w: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """Relative pose error over pairs ``delta`` frames apart: RMSE of translation (metres) and rotation (degrees).

    Per pair: ``E = (R_i^-1 R_j)^-1 (E_i^-1 E_j)`` with R reference and E estimate camera-to-world poses.
    """
    est, ref = np.asarray(est_c2w, np.float64), np.asarray(ref_c2w, np.float64)
    if len(est) <= delta:
        raise ValueError(f"RPE with delta {delta} needs more than {delta} matched poses")
    t_err, r_err = [], []
    for i in range(len(est) - delta):
        j = i + delta
        e = np.linalg.inv(np.linalg.inv(ref[i]) @ ref[j]) @ (np.linalg.inv(est[i]) @ est[j])
        t_err.append(np.linalg.norm(e[:3, 3]))
        cos = np.clip((np.trace(e[:3, :3]) - 1) / 2, -1.0, 1.0)
        r_err.append(np.degrees(np.arccos(cos)))
    return float(np.sqrt(np.mean(np.square(t_err)))), float(np.sqrt(np.mean(np.square(r_err))))
