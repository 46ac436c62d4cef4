"""Evaluating runs and trajectory files against references (``rrto-slam eval``).

A reference can be a TUM trajectory file, or any input folder whose source carries poses (7-Scenes, TUM RGB-D,
a COLMAP model, the synthetic generator's output). A run folder's own source is used when no reference is given.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rrto_slam.data.sources import VIDEO_EXTENSIONS
from rrto_slam.errors import InputError
from rrto_slam.evaluation import evaluate_trajectory
from rrto_slam.file_interface import ambiguous_stamps, read_tum_trajectory
from rrto_slam.run_folder import RunFolder
from rrto_slam.trajectory import Trajectory


def load_estimate(path: Path) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """``(timestamps, camera-to-world poses, run.json or None)`` of a run folder or a TUM trajectory file."""
    path = Path(path)
    if path.is_dir():
        folder = RunFolder(path)
        meta = folder.meta()
        ts, poses = folder.trajectory()
        return ts, poses, meta
    if not path.is_file():
        raise InputError(f"{path}: no such file or folder")
    ts, poses = read_tum_trajectory(path)
    return ts, poses, None


def load_reference(path: Path, stride: int = 1, max_frames: int | None = None,
                   **options) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps, camera-to-world poses)`` of a TUM file or of a dataset folder that carries poses (``options``:
    source options such as ``raw_depth``, which decides whose poses a 7-Scenes folder gives)."""
    from rrto_slam.data import open_source

    path = Path(path)
    if path.is_file() and path.suffix.lower() not in VIDEO_EXTENSIONS:
        return read_tum_trajectory(path)
    src = open_source(path, stride=stride, max_frames=max_frames, **options)
    if not src.has_poses:
        raise InputError(f"{path}: this {src.kind} input carries no reference poses")
    return src.reference_poses()


def evaluate(estimate: Path, gt: Path | None = None, align: str = "sim3", delta: int = 1,
             max_diff: float = 0.01, raw_depth: bool = False, t_offset: float = 0.0) -> dict:
    """The JSON object ``rrto-slam eval --json`` prints. ``t_offset``: seconds added to the estimate's timestamps
    before they are associated with the reference (evo's ``--t_offset``): a camera whose clock runs against the
    motion capture's, as TUM's Kinect does by some milliseconds."""
    if not math.isfinite(t_offset):
        raise InputError(f"--t-offset {t_offset}: the offset must be a finite number of seconds")
    if t_offset and (gt is None or Path(gt).is_dir()):
        raise InputError("--t-offset re-associates the estimate with a reference trajectory at its own rate: give "
                         "--gt the TUM file itself (e.g. DATASET/groundtruth.txt; a dataset folder's reference, "
                         "like a run's own source, is paired with the frames already)")
    if delta < 1:
        raise InputError(f"--delta {delta}: the RPE frame distance must be at least 1")
    if not max_diff >= 0:
        raise InputError(f"--max-diff {max_diff}: the association tolerance must be 0 or more seconds")
    ts, est, meta = load_estimate(estimate)
    if gt is None:
        if meta is None:
            raise InputError(f"{estimate}: give --gt (only a run folder knows its own source)")
        src = RunFolder(estimate).reopen_source()
        if not src.has_poses:
            raise InputError(f"{estimate}: the run's input ({src.path}) carries no reference poses; give --gt")
        ref_ts, ref = src.reference_poses()
        if len(ref_ts) == len(ts):  # one run over the same frames: pair by frame index
            est_m, ref_m = Trajectory(ts, est), Trajectory(ref_ts, ref)
        else:
            est_m, ref_m = Trajectory(ts, est).associate(Trajectory(ref_ts, ref), max_diff)
    else:
        est_m, ref_m = Trajectory(ts + t_offset, est).associate(Trajectory(*load_reference(gt, raw_depth=raw_depth)),
                                                                max_diff)
        _refuse_ambiguous(estimate, est_m.timestamps - t_offset)
        _refuse_ambiguous(gt, ref_m.timestamps)
    if len(est_m) < 3:
        raise InputError(f"{estimate}: only {len(est_m)} poses match the reference within {max_diff} s "
                         "(at least 3 are needed)")
    if delta >= len(est_m):
        raise InputError(f"--delta {delta}: the trajectory has {len(est_m)} matched poses, so the RPE frame "
                         f"distance can be at most {len(est_m) - 1}")
    out = evaluate_trajectory(est_m, ref_m, align=align, delta=delta).to_dict()
    out.update(evaluated_frames=len(est_m), frames=len(ts))  # the estimated poses that have a reference
    if t_offset:
        out["t_offset"] = t_offset
    if meta is not None and "novel_views" in meta:
        out.update({k: meta["novel_views"].get(k) for k in ("psnr", "ssim", "lpips")})
    return out


def _refuse_ambiguous(path: Path, matched: np.ndarray) -> None:
    """A matched timestamp that a TUM file gives two different poses makes the result depend on line order."""
    path = Path(path)
    if path.is_dir():
        path = path / "trajectory.txt"
    if not path.is_file() or path.suffix.lower() in VIDEO_EXTENSIONS:
        return
    ambiguous = ambiguous_stamps(path)
    for t in matched:
        if float(t) in ambiguous:
            a, b = ambiguous[float(t)]
            raise InputError(f"{path}:{a} and line {b}: timestamp {t:.6f} appears twice with different poses, and "
                             "a pose of the other trajectory is matched to it; keep one of the two lines")


def format_table(metrics: dict) -> str:
    rows = [("evaluated on", f"{metrics['evaluated_frames']} of {metrics['frames']} frames"),
            ("alignment", metrics["align"]),
            *([("timestamp offset (s)", f"{metrics['t_offset']:+.4f}")] if metrics.get("t_offset") else []),
            ("ATE RMSE (m)", f"{metrics['ate_rmse']:.4f}"),
            (f"RPE trans RMSE (m, delta {metrics['delta']})", f"{metrics['rpe_trans_rmse']:.4f}"),
            (f"RPE rot RMSE (deg, delta {metrics['delta']})", f"{metrics['rpe_rot_rmse_deg']:.3f}"),
            ("paper ATE (normalised)", f"{metrics['paper_ate']:.4f}"),
            ("paper RPE_t (x100)", f"{metrics['paper_rpe_t']:.4f}"),
            ("paper RPE_r (deg)", f"{metrics['paper_rpe_r']:.4f}")]
    for key in ("psnr", "ssim", "lpips"):
        if key in metrics:
            v = metrics[key]
            rows.append((key.upper(), "n/a" if v is None else f"{v:.4f}"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)
