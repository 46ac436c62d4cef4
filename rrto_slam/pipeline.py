"""The progressive tracking loop (DESIGN section 1) and the run folder it writes.

For each frame k > 0: track ``Delta_{k-1->k}`` against the frozen local model of frame k-1, commit
``P_k = Delta P_{k-1}`` (world-to-camera), grow and replay-train the global model, and build frame k's local
model for the next step. The stages are separate functions of their own modules; this file only sequences them.
"""

from __future__ import annotations

import csv
import json
import platform
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import __version__
from rrto_slam.config import Config
from rrto_slam.data import FrameSource
from rrto_slam.depth import fill_invalid, valid_mask
from rrto_slam.errors import InputError, RrtoError
from rrto_slam.evaluation import ate_rmse, path_length, rpe_rmse
from rrto_slam.file_interface import write_gaussian_ply, write_text_atomic, write_tum_trajectory
from rrto_slam.geometry import invert
from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.tracking import build_local_model, track_pose

FRAME_COLUMNS = ["index", "timestamp", "tracking_loss", "iterations", "converged", "local_fit_iters",
                 "local_psnr", "gaussians", "inserted", "ms"]

SENSOR_DEPTH_HELP = ("depth sources available: 'sensor' (TUM RGB-D, 7-Scenes, and the synthetic generator's "
                     "exact depth); monocular depth for plain videos and image folders is not available yet")


@dataclass
class RunResult:
    """What a finished run produced: camera-to-world poses per tracked frame and summary figures."""

    timestamps: np.ndarray
    poses_c2w: np.ndarray
    gt_c2w: list[np.ndarray | None]
    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def check_depth(source: FrameSource, cfg: Config) -> None:
    if cfg.depth not in ("auto", "sensor"):
        raise InputError(f"unknown depth source {cfg.depth!r}; {SENSOR_DEPTH_HELP}")
    if not source.has_depth:
        raise InputError(f"{source.path}: the input has no depth; {SENSOR_DEPTH_HELP}")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _package_versions() -> dict:
    import cv2
    import gtsam  # noqa: F401
    import numba

    versions = {"rrto_slam": __version__, "python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "numba": numba.__version__, "opencv": cv2.__version__}
    try:
        from importlib.metadata import version

        versions["gtsam"] = version("gtsam")
    except Exception:  # noqa: BLE001 - the version string is informational only
        pass
    return versions


def track_sequence(source: FrameSource, cfg: Config, out_dir: Path | None = None, progress: bool = True) -> RunResult:
    """Run the pipeline over ``source`` and, with ``out_dir``, write the run folder.

    The run folder holds trajectory.txt (TUM, camera-to-world), gaussians.ply (3DGS layout), run.json and
    frames.csv. A run that fails part-way keeps the frames tracked so far in those files, with run.json's
    ``status`` saying so.
    """
    check_depth(source, cfg)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if out_dir is not None:
        _prepare_out(out_dir)
    cam = source.intrinsics
    backend = cfg.backend
    gmap = GlobalMap(cam, cfg.mapping, backend, cfg.seed) if cfg.mapping.enabled else None
    timings = {"local_model": 0.0, "tracking": 0.0, "mapping": 0.0}
    timestamps, poses_w2c, gt, rows = [], [], [], []
    t_start = time.perf_counter()
    status, error = "complete", None
    bar = _progress(len(source), progress)
    local = None
    current = None
    try:
        for k, frame in enumerate(source):
            current = frame.index
            t0 = time.perf_counter()
            rgb = torch.from_numpy(frame.rgb)
            depth = torch.from_numpy(frame.depth) if frame.depth is not None else None
            row = {"index": frame.index, "timestamp": frame.timestamp}
            if k == 0:
                pose = torch.eye(4, dtype=torch.float64)
                row.update(tracking_loss=0.0, iterations=0, converged=True)
            else:
                t = time.perf_counter()
                init = torch.eye(4, dtype=torch.float64)  # the photometric variant: identity initialisation
                res = track_pose(local.cloud, cam, rgb, depth, init, cfg.tracking, backend, local.median_depth)
                timings["tracking"] += time.perf_counter() - t
                pose = res.delta @ poses_w2c[-1]
                row.update(tracking_loss=res.loss, iterations=res.iters, converged=res.converged)
            t = time.perf_counter()
            inserted = gmap.add_frame(rgb, depth, pose.float()) if gmap is not None else 0
            timings["mapping"] += time.perf_counter() - t
            t = time.perf_counter()
            if k + 1 < len(source):  # the last frame's local model would never be used
                filled = torch.from_numpy(fill_invalid(frame.depth, valid_mask(frame.depth)))
                local = build_local_model(rgb, filled, cam, cfg.local, backend)
                row.update(local_fit_iters=local.iters, local_psnr=local.psnr)
            timings["local_model"] += time.perf_counter() - t
            row.update(gaussians=len(gmap) if gmap is not None else 0, inserted=inserted,
                       ms=(time.perf_counter() - t0) * 1000)
            timestamps.append(frame.timestamp)
            poses_w2c.append(pose)
            gt.append(frame.pose_c2w)
            rows.append(row)
            bar.update(1)
            bar.set_postfix(frame=frame.index, ms=f"{row['ms']:.0f}", loss=f"{row['tracking_loss']:.4f}")
    except (RrtoError, ValueError, RuntimeError) as exc:
        where = f"at source frame {current}: " if current is not None else ""
        status, error = "failed", f"{where}{type(exc).__name__}: {exc}"
    except KeyboardInterrupt:
        status, error = "interrupted", "KeyboardInterrupt"
    finally:
        bar.close()
    elapsed = time.perf_counter() - t_start
    poses_c2w = np.stack([invert(p).numpy() for p in poses_w2c]) if poses_w2c else np.zeros((0, 4, 4))
    result = RunResult(np.array(timestamps), poses_c2w, gt, rows)
    result.summary = {
        "status": status, "error": error, "variant": cfg.variant, "frames_total": len(source),
        "frames_tracked": len(poses_w2c), "frames_failed": len(source) - len(poses_w2c),
        "seconds_per_frame": elapsed / max(len(poses_w2c), 1), "seconds_total": elapsed,
        "stage_seconds": timings, "peak_rss_mb": _peak_rss_mb(),
        "gaussians": len(gmap) if gmap is not None else 0,
    }
    result.summary.update(evaluate_against_reference(result))
    if out_dir is not None:
        write_run(out_dir, source, cfg, result, gmap)
    if status == "failed":
        raise RrtoError(f"tracking stopped after {len(poses_w2c)} of {len(source)} frames ({error}); "
                        f"the frames tracked so far are in {out_dir}" if out_dir else error)
    if status == "interrupted":
        raise KeyboardInterrupt
    return result


def evaluate_against_reference(result: RunResult) -> dict:
    """ATE (Sim(3)-aligned, metres) and path length when the source carries reference poses."""
    pairs = [(e, g) for e, g in zip(result.poses_c2w, result.gt_c2w) if g is not None]
    if len(pairs) < 3:
        return {}
    est, ref = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    ate = ate_rmse(est, ref, "sim3")
    length = path_length(ref)
    rpe_t, rpe_r = rpe_rmse(est, ref, 1)
    return {"ate_rmse_sim3_m": ate, "rpe_trans_rmse_m": rpe_t, "rpe_rot_rmse_deg": rpe_r,
            "reference_path_length_m": length, "ate_percent_of_path": 100 * ate / length if length > 0 else None}


def _prepare_out(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write the run folder ({exc.strerror})") from None


def write_run(out_dir: Path, source: FrameSource, cfg: Config, result: RunResult, gmap: GlobalMap | None) -> None:
    if len(result.poses_c2w):
        write_tum_trajectory(out_dir / "trajectory.txt", result.timestamps, result.poses_c2w)
    if gmap is not None and gmap.cloud is not None:
        write_gaussian_ply(out_dir / "gaussians.ply", gmap.cloud)
    lines = [",".join(FRAME_COLUMNS)]
    for row in result.rows:
        lines.append(",".join(_fmt(row.get(c, "")) for c in FRAME_COLUMNS))
    write_text_atomic(out_dir / "frames.csv", "\n".join(lines) + "\n")
    doc = {
        **result.summary,
        "source": {"kind": source.kind, "path": str(source.path.resolve()), "stride": source.stride,
                   "max_frames": source.max_frames, "resolution": list(source.resolution),
                   "intrinsics": [source.intrinsics.fx, source.intrinsics.fy, source.intrinsics.cx,
                                  source.intrinsics.cy]},
        "config": cfg.to_dict(), "versions": _package_versions(),
    }
    write_text_atomic(out_dir / "run.json", json.dumps(doc, indent=2) + "\n")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_frames_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class _NoBar:
    def update(self, n):
        pass

    def set_postfix(self, **kw):
        pass

    def close(self):
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="tracking", dynamic_ncols=True)
