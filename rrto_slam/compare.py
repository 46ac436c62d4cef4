"""``rrto-slam compare``: several variants on the same frames and settings, one table and two figures.

Every variant's run folder is kept under the output folder, so any row can be re-evaluated with ``rrto-slam eval``.
``--with-open3d`` adds Open3D's frame-to-frame RGB-D odometry (hybrid colour + depth term) as a reference row,
``--with-colmap`` COLMAP on the same frames (:mod:`rrto_slam.colmap_baseline`), with the frames it registered.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from rrto_slam.config import Config
from rrto_slam.data import FrameSource
from rrto_slam.errors import DiskFullError, InputError, RrtoError
from rrto_slam.evaluation import align_trajectory, evaluate_frames, transition_errors
from rrto_slam.file_interface import save_figure, write_text_atomic, write_tum_trajectory
from rrto_slam.pipeline import RunResult, track_sequence
from rrto_slam.run_folder import RunFolder

log = logging.getLogger(__name__)

COLUMNS = [("variant", "variant", "{}"), ("psnr", "PSNR", "{:.2f}"), ("ssim", "SSIM", "{:.3f}"),
           ("lpips", "LPIPS", "{:.3f}"), ("ate_rmse", "ATE (m)", "{:.4f}"), ("rpe_trans_rmse", "RPE_t (m)", "{:.4f}"),
           ("rpe_rot_rmse_deg", "RPE_r (deg)", "{:.3f}"), ("paper_ate", "paper ATE", "{:.4f}"),
           ("paper_rpe_t", "paper RPE_t", "{:.3f}"), ("paper_rpe_r", "paper RPE_r", "{:.3f}"),
           ("confidence_spearman_trans", "Spearman(c, e_t)", "{:.2f}"), ("registered", "registered", "{}"),
           ("focal_px", "focal (px, native)", "{:.1f}"), ("seconds_per_frame", "s/frame", "{:.2f}")]
BASELINES = ("open3d", "colmap")  # folders of the reference rows beside the run folders


def compare(source: FrameSource, configs: dict[str, Config], out: Path, with_open3d: bool = False,
            progress: bool = True, reference: tuple[np.ndarray, np.ndarray] | None = None,
            max_diff: float = 0.01, overwrite: bool = False, with_colmap: bool = False,
            colmap_width: int | None = None) -> list[dict]:
    """Run each ``configs[name]`` on ``source`` into ``out/name``; write compare.md, compare.json and figures.

    ``with_colmap``: a row for COLMAP on the same frames (``colmap_width`` pixels wide, default native), its
    images, database and sparse model in ``out/colmap``.
    ``reference``: (timestamps, camera-to-world poses) to score against, for a source without its own poses (a
    video of a dataset sequence); each tracked frame takes the nearest reference pose within ``max_diff`` s.
    Every run folder is checked before the first run starts; runs already there are replaced only with
    ``overwrite``.
    """
    out = Path(out)
    _check_out(out, configs, overwrite)
    if with_open3d and not source.has_depth:
        raise InputError(f"{source.path}: the Open3D RGB-D odometry row needs depth")
    if reference is not None:
        ref = _reference_for(source, *reference, max_diff)
    elif not source.has_poses:
        raise InputError(f"{source.path}: compare needs reference poses to score the variants (give --gt)")
    else:
        ref = source.frame_references()
    n_ref = sum(r is not None for r in ref)
    if n_ref < 3:
        raise InputError(f"{source.path}: only {n_ref} of {len(ref)} frames have a reference pose; at least 3 are "
                         "needed to score the variants")
    out.mkdir(parents=True, exist_ok=True)
    rows, results, estimates = [], {}, {}
    ref_tracked = ref
    for name, cfg in configs.items():
        res = track_sequence(source, cfg, out / name, progress=progress, overwrite=overwrite)
        results[name] = res
        summary = res.summary
        if cfg.refine.iters > 0:  # --refine-iters: the scene scores are the refined run's
            from rrto_slam.refine import refine_after_tracking

            doc = refine_after_tracking(out / name, cfg.refine, progress=progress)
            summary = {**summary, "novel_views": doc.get("novel_views"), "refined": doc["refine"]}
        estimates[name], ref_tracked = _per_frame(source, res, ref)
        rows.append(_row(name, res.poses_c2w, ref_tracked, {**summary, "native_width": source.native_intrinsics.width}))
    if with_open3d:
        rows.append(_baseline("open3d-hybrid", estimates, lambda: _open3d_row(source, ref, out / "open3d")))
    if with_colmap:
        rows.append(_baseline("colmap", estimates, lambda: _colmap_row(source, ref, out / "colmap", colmap_width)))
    write_text_atomic(out / "compare.json", json.dumps(rows, indent=2) + "\n")
    write_text_atomic(out / "compare.md", format_markdown(rows, source))
    plot_trajectories(out / "trajectories.png", ref, estimates)
    with_c = {n: r for n, r in results.items() if any(c is not None for c in r.confidences)}
    if with_c:
        plot_confidence(out / "confidence.png", with_c, ref_tracked)
    return rows


def _per_frame(source: FrameSource, res: RunResult, ref: list) -> tuple[list, list]:
    """A run's pose per source frame (``None`` where a frame was held out, ``--eval-views``) and the reference of
    each tracked frame."""
    position = {source.source_index(k): k for k in range(len(source))}
    tracked = [position[int(row["index"])] for row in res.rows]
    poses: list = [None] * len(source)
    for k, pose in zip(tracked, res.poses_c2w):
        poses[k] = pose
    return poses, [ref[k] for k in tracked]


def _check_out(out: Path, configs: dict[str, Config], overwrite: bool) -> None:
    """A compare folder is new, empty, or one compare wrote (compare.json or run folders only)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a folder, this is a file")
    if out.is_dir() and not (out / "compare.json").is_file():
        foreign = [q for q in out.iterdir() if q.name not in BASELINES and not RunFolder(q).is_run()]
        if foreign:
            raise InputError(f"{out}: the folder holds files that are not a comparison's ({foreign[0].name}); "
                             "give --out a new or empty folder")
    for name in configs:
        RunFolder(out / name).check_new(overwrite)


def _reference_for(source: FrameSource, ref_ts: np.ndarray, ref: np.ndarray, max_diff: float) -> list:
    """Each selected frame's reference pose: the nearest in time within ``max_diff`` s, else ``None``."""
    from rrto_slam.trajectory import associate

    return [ref[j] if j >= 0 else None for j in associate(source.timestamps, ref_ts, max_diff)]


METRICS = ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "paper_ate", "paper_rpe_t", "paper_rpe_r")


def _row(name: str, poses: np.ndarray, ref: list, summary: dict) -> dict:
    m = evaluate_frames(poses, ref)
    row = {"variant": name, **{k: m.get(k) for k in (*METRICS, "evaluated_frames", "frames")}}
    if "ate_rmse" not in m:  # too few frames with a pose and a reference to align (a baseline that registered few)
        row["failed"] = f"{m['evaluated_frames']} of {m['frames']} frames have a pose to score (3 are needed)"
    row["seconds_per_frame"] = summary.get("seconds_per_frame")
    row["confidence_spearman_trans"] = summary.get("confidence_spearman_trans")
    bundle = summary.get("bundle") or {}
    if bundle.get("applied") and bundle.get("intrinsics") not in (None, "fixed"):  # the focal length it found
        row["focal_px"] = bundle["camera"]["fx"] * summary["native_width"] / bundle["size"][0]
    nv = summary.get("novel_views")
    for k in ("psnr", "ssim", "lpips"):
        row[k] = nv.get(k) if nv else None
    if "refined" in summary:
        r = summary["refined"]
        row["refined"] = f"{r['width']}x{r['height']}, {r['iterations_done']} iterations"
    return row


def _baseline(name: str, estimates: dict, run) -> dict:
    """A baseline's row (``run() -> (row, poses)``); one that fails is a row that says why, and the other rows'
    report is written all the same."""
    try:
        row, poses = run()
    except (RrtoError, RuntimeError, ValueError, OSError) as exc:
        if isinstance(exc, DiskFullError):
            raise
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        log.warning("%s: the baseline failed (%s)", name, reason)
        return {"variant": name, **dict.fromkeys(METRICS), "failed": reason}
    if row.get("failed"):
        log.warning("%s: no scores (%s)", name, row["failed"])
    estimates[name] = poses
    return row


def _open3d_row(source: FrameSource, ref: list, folder: Path) -> tuple[dict, list]:
    poses, spf = open3d_odometry(source)
    folder.mkdir(exist_ok=True)
    write_tum_trajectory(folder / "trajectory.txt", source.timestamps, poses)
    return _row("open3d-hybrid", poses, ref, {"seconds_per_frame": spf}), poses


def _colmap_row(source: FrameSource, ref: list, folder: Path, width: int | None) -> tuple[dict, list]:
    """COLMAP's row, scored on the frames it registered that have a reference (the others are missing), and its
    pose per frame (None where it registered none)."""
    from rrto_slam.colmap_baseline import run_colmap

    res = run_colmap(source, folder, width)
    got = [k for k, p in enumerate(res.poses_c2w) if p is not None]
    ts = np.asarray(source.timestamps)
    if got:
        write_tum_trajectory(folder / "trajectory.txt", ts[got], np.stack([res.poses_c2w[k] for k in got]))
    else:
        (folder / "trajectory.txt").unlink(missing_ok=True)
    poses = np.stack([p if p is not None else np.eye(4) for p in res.poses_c2w])
    scored = [r if res.poses_c2w[k] is not None else None for k, r in enumerate(ref)]
    row = _row("colmap", poses, scored, {"seconds_per_frame": res.seconds_per_frame})
    if not res.fixed_intrinsics and res.focal is not None:
        row["focal_px"] = res.focal * source.native_intrinsics.width / res.size[0]
    row["frames"] = len(ref)  # evaluated_frames counts what COLMAP registered and the reference has
    row["registered"] = f"{res.registered}/{len(res.poses_c2w)}"
    row["colmap"] = {"size": list(res.size), "fixed_intrinsics": res.fixed_intrinsics,
                     "registered": res.registered,
                     "focal_px": round(res.focal, 2) if res.focal is not None else None}
    return row, res.poses_c2w


def format_markdown(rows: list[dict], source: FrameSource) -> str:
    cols = [c for c in COLUMNS if any(r.get(c[0]) is not None for r in rows)]
    w, h = source.resolution
    lines = [f"# rrto-slam compare: {source.path.name}", "",
             f"{len(source)} frames (stride {source.stride}) at {w}x{h}. ATE after Sim(3) alignment; RPE over "
             "consecutive frames (RMSE); paper columns: CF-3DGS protocol (normalised trajectories, RPE_t x100, "
             f"means). {_evaluated_sentence(rows)}", "",
             "| " + " | ".join(c[1] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = ["–" if r.get(k) is None else fmt.format(r[k]) for k, _, fmt in cols]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [f"{r['variant']}: {r['failed']}" for r in rows if r.get("failed")]
    if failed:
        lines += ["", "No scores for " + "; ".join(failed) + "."]
    refined = [f"{r['variant']} ({r['refined']})" for r in rows if r.get("refined")]
    if refined:
        lines += ["", "PSNR, SSIM and LPIPS of the held-out views after `rrto-slam refine`: " + ", ".join(refined)
                  + "."]
    for r in rows:
        if "colmap" in r:
            c = r["colmap"]
            lines += ["", f"colmap: pycolmap {_pycolmap_version()}, CPU SIFT, sequential matching, incremental "
                      f"mapping on the same frames at {c['size'][0]}x{c['size'][1]}, "
                      + ("the input's intrinsics as a fixed PINHOLE camera" if c["fixed_intrinsics"] else
                         f"intrinsics estimated by COLMAP (focal length {c['focal_px']} px)")
                      + f". It registered {c['registered']} of {r['frames']} frames"
                      + ("; the others are missing from its scores" if c["registered"] < r["frames"] else "")
                      + ". COLMAP is monocular: its scale comes from the Sim(3) alignment."]
    return "\n".join(lines) + "\n"


def _pycolmap_version() -> str:
    from rrto_slam.file_interface import pycolmap

    return pycolmap.__version__


def _evaluated_sentence(rows: list[dict]) -> str:
    n, m = rows[0]["evaluated_frames"], rows[0]["frames"]
    if n == m:
        return f"Evaluated on all {m} frames."
    return f"Evaluated on {n} of {m} frames (the others have no reference pose within the association window)."


def open3d_odometry(source: FrameSource) -> tuple[np.ndarray, float]:
    """Frame-to-frame RGB-D odometry with Open3D's hybrid (colour + depth) term, chained; camera-to-world poses
    and seconds per frame of the odometry alone."""
    import open3d as o3d

    cam = source.intrinsics
    intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    option = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    poses, prev, elapsed = [np.eye(4)], None, 0.0
    for frame in source:
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray((frame.rgb * 255).astype(np.uint8))),
            o3d.geometry.Image(np.ascontiguousarray(frame.depth.astype(np.float32))), depth_scale=1.0,
            depth_trunc=1e3, convert_rgb_to_intensity=True)
        if prev is not None:
            t = time.perf_counter()
            ok, trans, _ = o3d.pipelines.odometry.compute_rgbd_odometry(rgbd, prev, intr, np.eye(4), jac, option)
            elapsed += time.perf_counter() - t
            # trans maps the current camera's coordinates into the previous one's
            poses.append(poses[-1] @ (trans if ok else np.eye(4)))
        prev = rgbd
    return np.stack(poses), elapsed / max(len(poses) - 1, 1)


def plot_trajectories(path: Path, ref: list, estimates: dict[str, np.ndarray]) -> None:
    """Reference and every estimate after Sim(3) alignment (on the frames with a reference, ``ref`` one pose or
    ``None`` per frame): top (x-z) and side (x-y) views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = [k for k, r in enumerate(ref) if r is not None]
    ref_all = np.stack([ref[k] for k in keep])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (i, j, title) in zip(axes, ((0, 2, "top (x-z)"), (0, 1, "side (x-y)"))):
        ax.plot(ref_all[:, i, 3], ref_all[:, j, 3], "k-", lw=2, label="reference")
        for name, est in estimates.items():
            both = [k for k in keep if est[k] is not None]  # a baseline may leave frames without a pose
            if len(both) < 3:
                continue
            al = align_trajectory(np.stack([est[k] for k in both]), np.stack([ref[k] for k in both]), "sim3")
            ax.plot(al[:, i, 3], al[:, j, 3], lw=1.2, label=name)
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_confidence(path: Path, results: dict[str, RunResult], ref: list) -> None:
    """c_k per frame above the translational and rotational errors of the tracked transitions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for name, res in results.items():
        c = np.array([np.nan if v is None else v for v in res.confidences])
        t_err, r_err = transition_errors(res.deltas, ref)
        k = np.arange(1, len(c))
        axes[0].plot(k, c[1:], label=name)
        axes[1].plot(k, 100 * t_err, label=name)
        axes[2].plot(k, r_err, label=name)
    axes[0].set_ylabel("c_k")
    axes[1].set_ylabel("e_t of transition (cm)")
    axes[2].set_ylabel("e_R of transition (deg)")
    axes[2].set_xlabel("frame")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
