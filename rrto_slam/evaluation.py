"""Trajectory metrics against a reference (docs/design.md section 6).

Conventions follow evo (Grupp, "evo: Python package for the evaluation of odometry and SLAM"): poses are
camera-to-world; association by nearest timestamp within ``max_diff`` seconds, starting from the trajectory with
fewer poses; ATE is the RMSE of the translation part of ``ref_i^-1 est_i`` after Umeyama alignment of the
positions (SE(3) or Sim(3)); RPE compares ``(ref_i^-1 ref_j)^-1 (est_i^-1 est_j)`` for pairs ``delta`` frames apart.
The paper protocol is CF-3DGS's: both trajectories centred and scaled to unit norm, Sim(3)-aligned, ATE (RMSE),
RPE over consecutive frames as means, translation x100 and rotation in degrees.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from rrto_slam.geometry import rotation_angle
from rrto_slam.trajectory import ALIGNMENTS, Trajectory, align_trajectory  # noqa: F401 - re-exported


@dataclass
class TrajectoryMetrics:
    """Every figure of one estimate against its reference, under the key names that ``rrto-slam eval --json``,
    run.json and compare.json all use (metres and degrees; ``paper_*`` in the paper's normalised units)."""

    ate_rmse: float
    rpe_trans_rmse: float
    rpe_rot_rmse_deg: float
    paper_ate: float
    paper_rpe_t: float
    paper_rpe_r: float
    pairs: int
    align: str
    delta: int
    reference_path_length: float
    ate_percent_of_path: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def associate_trajectories(ts_est, est_c2w, ts_ref, ref_c2w, max_diff: float = 0.01):
    """Matched ``(est (M, 4, 4), ref (M, 4, 4))`` by nearest timestamp within ``max_diff`` (evo's rule; see
    :meth:`rrto_slam.trajectory.Trajectory.associate`)."""
    est, ref = Trajectory(ts_est, est_c2w).associate(Trajectory(ts_ref, ref_c2w), max_diff)
    return est.poses, ref.poses


def relative_errors(est_c2w: np.ndarray, ref_c2w: np.ndarray, delta: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (i, i + delta): translation error (scene units) and rotation error (degrees) of the relative pose."""
    est, ref = np.asarray(est_c2w, np.float64), np.asarray(ref_c2w, np.float64)
    if delta < 1:
        raise ValueError(f"RPE delta must be at least 1, got {delta}")
    if len(est) <= delta:
        raise ValueError(f"RPE with delta {delta} needs more than {delta} matched poses")
    rel_est = np.linalg.inv(est[:-delta]) @ est[delta:]
    rel_ref = np.linalg.inv(ref[:-delta]) @ ref[delta:]
    e = np.linalg.inv(rel_ref) @ rel_est
    return np.linalg.norm(e[:, :3, 3], axis=-1), np.degrees(rotation_angle(e[:, :3, :3]))


def paper_metrics(est_c2w: np.ndarray, ref_c2w: np.ndarray) -> tuple[float, float, float]:
    """CF-3DGS's protocol: ``(ATE, RPE_t x 100, RPE_r in degrees)`` on centred, unit-norm, Sim(3)-aligned paths."""
    est, ref = np.array(est_c2w, np.float64), np.array(ref_c2w, np.float64)
    for poses in (est, ref):
        poses[:, :3, 3] -= poses[:, :3, 3].mean(0)
        norm = np.linalg.norm(poses[:, :3, 3])
        if norm > 0:
            poses[:, :3, 3] /= norm
    est = align_trajectory(est, ref, "sim3")
    t_err, r_err = relative_errors(est, ref, 1)
    return _position_rmse(est, ref), 100.0 * float(t_err.mean()), float(r_err.mean())


def evaluate_trajectory(est: Trajectory | np.ndarray, ref: Trajectory | np.ndarray, align: str = "sim3",
                        delta: int = 1) -> TrajectoryMetrics:
    """The one metrics function: matched camera-to-world poses (trajectories, or (N, 4, 4) arrays) pose for pose."""
    est = np.asarray(est.poses if isinstance(est, Trajectory) else est, np.float64)
    ref_poses = np.asarray(ref.poses if isinstance(ref, Trajectory) else ref, np.float64)
    if len(est) != len(ref_poses):
        raise ValueError(f"{len(est)} estimated and {len(ref_poses)} reference poses: associate them first")
    if len(est) < 3:
        raise ValueError(f"trajectory metrics need at least 3 matched poses, got {len(est)}")
    aligned = align_trajectory(est, ref_poses, align)
    ate = _position_rmse(aligned, ref_poses)
    t_err, r_err = relative_errors(aligned, ref_poses, delta)
    paper = paper_metrics(est, ref_poses)
    length = path_length(ref_poses)
    return TrajectoryMetrics(ate, float(np.sqrt((t_err**2).mean())), float(np.sqrt((r_err**2).mean())), *paper,
                             pairs=len(est), align=align, delta=delta, reference_path_length=length,
                             ate_percent_of_path=100 * ate / length if length > 0 else None)


def ate_rmse(est_c2w: np.ndarray, ref_c2w: np.ndarray, align: str = "sim3") -> float:
    """Absolute trajectory error (RMSE of camera-centre distances) after alignment; poses (N, 4, 4) matched."""
    if len(est_c2w) < 3:
        raise ValueError("ATE needs at least 3 matched poses")
    return _position_rmse(align_trajectory(est_c2w, ref_c2w, align), ref_c2w)


def _position_rmse(aligned_c2w: np.ndarray, ref_c2w: np.ndarray) -> float:
    """The ATE formula: RMSE of the distances between aligned and reference camera centres."""
    d = np.asarray(aligned_c2w)[:, :3, 3] - np.asarray(ref_c2w)[:, :3, 3]
    return float(np.sqrt((d**2).sum(1).mean()))


def path_length(c2w: np.ndarray) -> float:
    return Trajectory(np.zeros(len(c2w)), c2w).path_length()


def rpe_rmse(est_c2w: np.ndarray, ref_c2w: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """RMSE of the relative pose error over pairs ``delta`` frames apart: translation and rotation (degrees)."""
    t_err, r_err = relative_errors(est_c2w, ref_c2w, delta)
    return float(np.sqrt((t_err**2).mean())), float(np.sqrt((r_err**2).mean()))


def transition_errors(deltas_w2c: list, ref_c2w) -> tuple[np.ndarray, np.ndarray]:
    """Error of each tracked transition ``Delta_hat_{k-1->k}`` (world-to-camera) against the reference motion.

    ``ref_c2w``: one camera-to-world reference pose per frame, ``None`` where the frame has none (a gap in a motion
    capture). Returns translation errors (scene units) and rotation errors (degrees) for k = 1..N-1; a transition
    whose delta is ``None`` or one of whose frames has no reference is NaN.
    """
    t_err, r_err = np.full(len(ref_c2w) - 1, np.nan), np.full(len(ref_c2w) - 1, np.nan)
    for k in range(1, len(ref_c2w)):
        d = deltas_w2c[k]
        if d is None or ref_c2w[k] is None or ref_c2w[k - 1] is None:
            continue
        # Delta_{k-1->k} = P_k P_{k-1}^{-1}, P = c2w^-1
        true = np.linalg.inv(np.asarray(ref_c2w[k], np.float64)) @ np.asarray(ref_c2w[k - 1], np.float64)
        e = np.linalg.inv(true) @ np.asarray(d, np.float64)
        t_err[k - 1] = np.linalg.norm(e[:3, 3])
        r_err[k - 1] = np.degrees(rotation_angle(e[:3, :3]))
    return t_err, r_err


def evaluate_frames(est_c2w: np.ndarray, ref_c2w: list, deltas_w2c: list | None = None,
                    confidences: list | None = None) -> dict:
    """A run scored on the frames that have a reference: ``ref_c2w`` holds one pose per tracked frame, ``None``
    where the reference has none within the association window (a motion-capture gap).

    Returns :func:`evaluate_trajectory`'s metrics (Sim(3), delta 1) over the frames with a reference, plus
    ``evaluated_frames`` and ``frames`` (N of M), and, given the tracked deltas and their c_k, the Spearman
    correlations of c_k with the error of each transition whose two frames have a reference. Fewer than three
    frames with a reference: the counts only.
    """
    keep = [k for k, r in enumerate(ref_c2w) if r is not None]
    out = {"evaluated_frames": len(keep), "frames": len(ref_c2w)}
    if len(keep) < 3:
        return out
    est = np.asarray(est_c2w, np.float64)[keep]
    ref = np.stack([np.asarray(ref_c2w[k], np.float64) for k in keep])
    out.update(evaluate_trajectory(est, ref, "sim3", 1).to_dict())
    if deltas_w2c is not None and confidences is not None and any(c is not None for c in confidences):
        t_err, r_err = transition_errors(deltas_w2c, ref_c2w)
        conf = np.array([np.nan if c is None else c for c in confidences[1:]])
        out["confidence_spearman_trans"] = _finite_or_none(spearman(conf, t_err))
        out["confidence_spearman_rot"] = _finite_or_none(spearman(conf, r_err))
    return out


def _finite_or_none(x: float) -> float | None:
    return x if np.isfinite(x) else None


def spearman(a, b) -> float:
    """Spearman rank correlation (ties get their average rank); NaN pairs are dropped."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    if len(a) < 3:
        return float("nan")
    ra, rb = _ranks(a), _ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x), dtype=np.float64)
    for v in np.unique(x):  # average rank over ties
        tie = x == v
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks
