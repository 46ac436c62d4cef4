"""How far to trust a dataset's reference poses, and where a run's transitions disagree with them.

    python tools/reference_check.py smoothness $DATA/7scenes-redkitchen-dev
    python tools/reference_check.py fit $DATA/7scenes-redkitchen-dev --stride 5 --transitions 10
    python tools/reference_check.py fit $DATA/7scenes-redkitchen-dev --first 22 --transitions 5
    python tools/reference_check.py transitions runs/7s-compare/rrto-graph
    python tools/reference_check.py pnp $DATA/rgbd_dataset_freiburg1_rpy-dev --stride 5 --resolution 320x240
    python tools/reference_check.py scale-noise $DATA/rgbd_dataset_freiburg1_rpy-dev --stride 5
    python tools/reference_check.py depth-bias $DATA/rgbd_dataset_freiburg1_rpy-dev --stride 5 --save M.npy
    python tools/reference_check.py corrected-track M.npy --gain 1 -- $DATA/rgbd_dataset_freiburg1_rpy-dev \
        --stride 5 --resolution 160x120 --out RUN

``smoothness``: second differences of the reference positions at the native frame rate (a hand-held camera's
acceleration is smooth; jitter and jumps here are the reference's own). ``fit``: for N transitions at the given
stride (from the ``--first``-th, 0-based, in strided frames), frame k is tracked against frame k-1's local model
(sensor depth, the default preset); the colour and depth residuals (mean absolute, over the same pixels and
splats) and the robust cost the tracker's full-resolution level minimises are compared at the tracked relative
pose and at the reference's: where the reference fits the images far worse, its transition is in doubt.
``transitions``: the translational and rotational error of every committed transition of a run against its source's
reference poses, with c_k beside it, then a summary (median errors, how many transitions are off by more than
``--over-deg`` degrees, the scale of the Sim(3) alignment and both path lengths, the reference positions' spread
(standard deviation along each of their principal axes: the scale is fitted to it), per camera axis the slope of the
estimated step on the reference's and the error's RMS, the lever arm that best explains the errors as the reference
tracking a point off the optical centre, Spearman of c_k with the error and with the reference step length).
``pnp``: every transition estimated by the tracker's sparse-feature start alone
(ORB matches to frame k-1 lifted by its sensor depth, PnP-RANSAC; no photometric solve) at the given resolution (the
ORB patch grows with it), against the reference: its translation and rotation error per transition, then their
medians beside the median reference step. ``scale-noise``: what the Sim(3) scale of ``transitions`` reads for a
given translation error per transition: the reference's own transitions, each with seeded Gaussian translation
noise of the given RMS added, chained and aligned to the reference; the median and 10th / 90th percentiles of the
scale over ``--draws`` draws per level (a trajectory that mostly turns in place has a small spread of positions,
so its scale falls with noise that a long path would not show). ``depth-bias``: where in the image the depth
disagrees with the reference's motion: each frame's sensor depth moved into the frame ``--stride`` later by the
reference's relative pose and compared there with that frame's own depth (nearest pixel, depths within 10 %), the
relative residual (measured - predicted) / predicted averaged per pixel over the sequence; its mean, a 4x4 grid of
the image and rings of the normalised radius. A bias fixed to the sensor's pixels shows as the difference between
where a point was seen and where it is seen next (a constant gain cancels), mixed with the reference's own pose
errors: it says whether depth errors follow the image position, not what the sensor's calibration is.
``--run RUN`` does the same with a run's own frames and committed poses (no
reference: what the tracker could measure of its sensor itself), pairs ``--stride`` frames apart in the run.
``--save`` writes the per-pixel map (smoothed, at the resolution given) as .npy. ``corrected-track``: ``rrto-slam
track`` (the arguments after ``--``) with every sensor depth frame divided by ``1 + gain * map``: how far the
trajectory follows such a correction; the map must be at the resolution tracked. One JSON line each (the
tracking run prints `track`'s own output).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

from rrto_slam.config import FeatureConfig, load_config
from rrto_slam.data import open_source, parse_resolution
from rrto_slam.depth import fill_invalid, valid_mask
from rrto_slam.evaluation import path_length, spearman
from rrto_slam.geometry import rotation_angle, umeyama
from rrto_slam.run_folder import RunFolder
from rrto_slam.tracking import AlignmentLevel, build_local_model, feature_delta, level_config, track_pose


def smoothness(path: Path) -> dict:
    _, poses = open_source(path).reference_poses()
    acc = np.linalg.norm(poses[2:, :3, 3] - 2 * poses[1:-1, :3, 3] + poses[:-2, :3, 3], axis=1) * 1000
    worst = np.argsort(acc)[::-1][:3] + 1
    return {"check": "smoothness", "frames": len(poses), "second_difference_mm_median": round(float(np.median(acc)), 2),
            "p90": round(float(np.percentile(acc, 90)), 2), "max": round(float(acc.max()), 2),
            "worst_frames": [int(i) for i in worst]}


def fit(path: Path, stride: int, resolution: tuple[int, int], transitions: int, first: int = 0) -> list[dict]:
    cfg = load_config("default")
    src = open_source(path, stride=stride, resolution=resolution, max_frames=first + transitions + 1)
    if first < 0 or first + 1 >= len(src):
        raise SystemExit(f"--first {first}: the sequence has {len(src)} frames at stride {stride}, so no transition "
                         "starts there")
    frames = [src[k] for k in range(first, len(src))]
    rows = []
    for k in range(1, len(frames)):
        a, b = frames[k - 1], frames[k]
        rgb_b, depth_b = torch.from_numpy(b.rgb), torch.from_numpy(b.depth)
        measured = valid_mask(a.depth)
        local = build_local_model(torch.from_numpy(a.rgb), torch.from_numpy(fill_invalid(a.depth, measured)),
                                  src.intrinsics, cfg.local, cfg.backend, torch.from_numpy(measured))
        tracked = track_pose(local.cloud, src.intrinsics, rgb_b, depth_b, torch.eye(4, dtype=torch.float64),
                             cfg.tracking, cfg.backend, local.median_depth, local.measured).delta
        reference = torch.from_numpy(np.linalg.inv(b.pose_c2w) @ a.pose_c2w)
        # the full-resolution level's own cost (depth weight, measured splats): what the tracker minimised last
        level = AlignmentLevel(local.cloud, src.intrinsics, rgb_b, depth_b, 1, level_config(cfg.tracking, 1),
                               cfg.backend, local.measured)
        r_t, mask = level.residuals(tracked)
        r_g, _ = level.residuals(reference, mask)
        err = (tracked @ torch.linalg.inv(reference)).numpy()
        (c_t, d_t), (c_g, d_g) = _mean_abs(r_t, mask), _mean_abs(r_g, mask)
        rows.append({"check": "fit", "frame": b.index, "tracked_vs_reference_cm": round(100 * float(np.linalg.norm(
            err[:3, 3])), 2), "colour_tracked": c_t, "colour_reference": c_g, "depth_mm_tracked": d_t,
            "depth_mm_reference": d_g, "cost_tracked": round(level.cost(r_t, mask)[0], 6),
            "cost_reference": round(level.cost(r_g, mask)[0], 6)})
    return rows


def _mean_abs(r: torch.Tensor, mask) -> tuple[float, float]:
    """Mean absolute colour residual and depth residual (mm) over the masked pixels / splats."""
    n_col = mask[0].numel() * 3
    colour = float(r[:n_col].abs().sum()) / max(3 * int(mask[0].sum()), 1)
    depth = float(r[n_col:].abs().sum()) / max(int(mask[1].sum()), 1)
    return round(colour, 5), round(depth * 1000, 3)


def transitions(run: Path, over_deg: float = 2.0) -> list[dict]:
    folder = RunFolder(run)
    _, ref = folder.reopen_source().reference_poses()
    _, est = folder.trajectory()
    rows = list(csv.DictReader(open(run / "frames.csv", newline="")))
    out, steps_est, steps_ref, turns_ref = [], [], [], []
    for k in range(1, len(est)):
        d_est, d_ref = np.linalg.inv(est[k - 1]) @ est[k], np.linalg.inv(ref[k - 1]) @ ref[k]
        steps_est.append(d_est[:3, 3])
        steps_ref.append(d_ref[:3, 3])
        turns_ref.append(d_ref[:3, :3])
        off = np.linalg.inv(d_ref) @ d_est
        err = np.linalg.norm(off[:3, 3])
        c = rows[k].get("c", "")
        out.append({"check": "transition", "frame": int(rows[k]["index"]), "error_cm": round(100 * float(err), 2),
                    "error_deg": round(float(np.degrees(rotation_angle(off[:3, :3]))), 3),
                    "step_cm": round(100 * float(np.linalg.norm(d_ref[:3, 3])), 2),
                    "c": round(float(c), 3) if c not in ("", None) else None})
    err, step = [r["error_cm"] for r in out], [r["step_cm"] for r in out]
    summary = {"check": "transitions_summary", "transitions": len(out),
               "median_error_cm": round(float(np.median(err)), 2) if out else None,
               "median_error_deg": round(float(np.median([r["error_deg"] for r in out])), 3) if out else None,
               f"over_{over_deg:g}_deg": sum(r["error_deg"] > over_deg for r in out)}
    if len(est) >= 3:
        scale, _, _ = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=True)
        centred = ref[:, :3, 3] - ref[:, :3, 3].mean(0)
        spread = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(ref))
        summary.update(sim3_scale=round(float(scale), 3), path_m=round(float(path_length(est)), 3),
                       reference_path_m=round(float(path_length(ref)), 3),
                       reference_spread_cm=[round(100 * float(v), 2) for v in spread])
    if out:
        summary.update(_axes(np.array(steps_est), np.array(steps_ref), np.array(turns_ref)))
    if any(r["c"] is not None for r in out):
        c = [np.nan if r["c"] is None else r["c"] for r in out]
        summary.update(spearman_c_error=round(spearman(c, err), 3), spearman_c_step=round(spearman(c, step), 3))
    out.append(summary)
    return out


def _axes(est: np.ndarray, ref: np.ndarray, turns: np.ndarray) -> dict:
    """Per camera axis (x right, y down, z forward, in frame k-1): the slope of the estimated step regressed on the
    reference's and the translation error's RMS; and the lever arm d (camera frame) that best explains the errors as
    the reference tracking a point d off the optical centre (error = (R_ref - I) d), with the RMS before and after;
    None where the turns are too small to tell a lever arm (the smallest singular value of the stacked R_ref - I
    under 0.1)."""
    err = est - ref
    slope = (est * ref).sum(0) / np.maximum((ref * ref).sum(0), 1e-300)
    out = {"axis_slope": [round(float(v), 3) for v in slope],
           "axis_error_rms_cm": [round(100 * float(v), 3) for v in np.sqrt((err ** 2).mean(0))],
           "lever_arm_cm": None, "lever_arm_rms_cm": None}
    a = (turns - np.eye(3)[None]).reshape(-1, 3)
    if np.linalg.svd(a, compute_uv=False)[-1] >= 0.1:
        arm = np.linalg.lstsq(a, err.reshape(-1), rcond=None)[0]
        rest = err.reshape(-1) - a @ arm
        out.update(lever_arm_cm=[round(100 * float(v), 2) for v in arm],
                   lever_arm_rms_cm=[round(100 * float(np.sqrt((err ** 2).mean())), 3),
                                     round(100 * float(np.sqrt((rest ** 2).mean())), 3)])
    return out


def pnp(path: Path, stride: int, resolution: tuple[int, int]) -> list[dict]:
    src = open_source(path, stride=stride, resolution=resolution)
    cfg = FeatureConfig(patch=min(31, round(FeatureConfig.patch * resolution[0] / 160) | 1))
    frames = [src[k] for k in range(len(src))]
    rows = []
    for a, b in zip(frames[:-1], frames[1:]):
        if a.pose_c2w is None or b.pose_c2w is None or a.depth is None:
            continue
        reference = np.linalg.inv(b.pose_c2w) @ a.pose_c2w  # Delta_{a->b}, world-to-camera
        est = feature_delta(a.rgb, a.depth, b.rgb, src.intrinsics, cfg)
        row = {"check": "pnp", "frame": b.index, "step_cm": round(100 * float(np.linalg.norm(reference[:3, 3])), 2),
               "inliers": est.inliers if est is not None else 0, "error_cm": None, "error_deg": None}
        if est is not None:
            off = np.linalg.inv(reference) @ est.delta
            row.update(error_cm=round(100 * float(np.linalg.norm(off[:3, 3])), 2),
                       error_deg=round(float(np.degrees(rotation_angle(off[:3, :3]))), 3))
        rows.append(row)
    found = [r for r in rows if r["error_cm"] is not None]
    rows.append({"check": "pnp_summary", "resolution": f"{resolution[0]}x{resolution[1]}", "transitions": len(rows),
                 "estimated": len(found),
                 "median_error_cm": round(float(np.median([r["error_cm"] for r in found])), 2) if found else None,
                 "median_error_deg": round(float(np.median([r["error_deg"] for r in found])), 3) if found else None,
                 "median_step_cm": round(float(np.median([r["step_cm"] for r in rows])), 2) if rows else None})
    return rows


def scale_noise(path: Path, stride: int, noise_cm: list[float], draws: int = 50, seed: int = 0) -> list[dict]:
    _, ref = open_source(path, stride=stride).reference_poses()
    ref = np.asarray(ref, np.float64)
    rng = np.random.default_rng(seed)
    rows = []
    for sigma in noise_cm:
        scales = []
        for _ in range(draws):
            est = [ref[0]]
            for k in range(1, len(ref)):
                rel = np.linalg.inv(ref[k - 1]) @ ref[k]
                rel[:3, 3] += rng.normal(size=3) * sigma / 100 / np.sqrt(3)  # RMS of the 3-vector: sigma
                est.append(est[-1] @ rel)
            scales.append(umeyama(np.asarray(est)[:, :3, 3], ref[:, :3, 3], with_scale=True)[0])
        rows.append({"check": "scale_noise", "stride": stride, "noise_cm": sigma, "draws": draws,
                     "sim3_scale_median": round(float(np.median(scales)), 3),
                     "p10": round(float(np.percentile(scales, 10)), 3),
                     "p90": round(float(np.percentile(scales, 90)), 3)})
    return rows


def depth_bias(path: Path, stride: int, resolution: tuple[int, int], save: Path | None = None,
               smooth_px: float = 8.0, run: Path | None = None) -> list[dict]:
    import cv2

    if run is None:
        src = open_source(path, resolution=resolution)
        frames = [src[k] for k in range(len(src))]
    else:  # the run's own frames (as it read them) at its own committed poses, in place of the reference's
        folder = RunFolder(run)
        src = folder.reopen_source()
        _, poses = folder.trajectory()
        frames = [src[k] for k in range(len(src))]
        if len(poses) != len(frames):
            raise SystemExit(f"{run}: {len(poses)} poses for {len(frames)} frames")
        for frame, pose in zip(frames, poses):
            frame.pose_c2w = pose
    cam = src.intrinsics
    if not frames or frames[0].depth is None:
        raise SystemExit(f"{run or path}: no depth frames to compare (an RGB-D dataset is needed)")
    h, w = frames[0].depth.shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones((h, w))], -1)
    total, count = np.zeros((h, w)), np.zeros((h, w))
    pairs = 0
    for a, b in zip(frames[:-stride], frames[stride:]):
        if a.pose_c2w is None or b.pose_c2w is None or a.depth is None or b.depth is None:
            continue
        pairs += 1
        delta = np.linalg.inv(b.pose_c2w) @ a.pose_c2w  # frame a's camera to frame b's
        seen = a.depth > 0
        moved = (rays[seen] * a.depth[seen][:, None]) @ delta[:3, :3].T + delta[:3, 3]
        z = moved[:, 2]
        front = z > 1e-6
        ub = np.round(moved[front, 0] / z[front] * cam.fx + cam.cx).astype(int)
        vb = np.round(moved[front, 1] / z[front] * cam.fy + cam.cy).astype(int)
        z = z[front]
        inside = (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
        ub, vb, z = ub[inside], vb[inside], z[inside]
        measured = b.depth[vb, ub]
        ok = (measured > 0) & (np.abs(measured - z) < 0.1 * z)
        np.add.at(total, (vb[ok], ub[ok]), (measured[ok] - z[ok]) / z[ok])
        np.add.at(count, (vb[ok], ub[ok]), 1)
    pct = lambda t, c: round(100 * float(t.sum() / max(c.sum(), 1)), 3)  # noqa: E731
    grid = [[pct(total[i * h // 4:(i + 1) * h // 4, j * w // 4:(j + 1) * w // 4],
                 count[i * h // 4:(i + 1) * h // 4, j * w // 4:(j + 1) * w // 4]) for j in range(4)] for i in range(4)]
    radius = np.hypot(rays[..., 0], rays[..., 1])
    edges = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7]
    rings = [{"r": [lo, hi], "residual_pct": pct(total[(radius >= lo) & (radius < hi)],
                                                  count[(radius >= lo) & (radius < hi)])}
             for lo, hi in zip(edges[:-1], edges[1:]) if ((radius >= lo) & (radius < hi)).any()]
    row = {"check": "depth_bias", "stride": stride, "resolution": f"{w}x{h}", "pairs": pairs,
           "pixels_compared": int(count.sum()), "mean_residual_pct": pct(total, count), "grid_pct": grid,
           "rings": rings}
    if save is not None:
        smooth = cv2.GaussianBlur(total, (0, 0), smooth_px) / np.maximum(cv2.GaussianBlur(count, (0, 0), smooth_px),
                                                                          1e-12)
        np.save(save, smooth.astype(np.float32))
        row.update(saved=str(save), map_range_pct=[round(100 * float(smooth.min()), 3),
                                                   round(100 * float(smooth.max()), 3)])
    return [row]


def corrected_track(correction: Path, gain: float, track_args: list[str]) -> int:
    import rrto_slam.pipeline as pipeline
    from rrto_slam.cli import main as rrto_main

    try:
        factor = 1.0 + gain * np.load(correction).astype(np.float32)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{correction}: not a map written by depth-bias --save ({exc})") from None
    original = pipeline.Tracker._sensor_depth

    def corrected(self, frame):
        depth = original(self, frame)
        if depth is None:
            return None
        if depth.shape != factor.shape:
            raise SystemExit(f"{correction}: a {factor.shape[1]}x{factor.shape[0]} map for "
                             f"{depth.shape[1]}x{depth.shape[0]} depth frames")
        return np.where(depth > 0, depth / factor, 0).astype(np.float32)

    pipeline.Tracker._sensor_depth = corrected
    try:
        return rrto_main(["track", *track_args])
    finally:
        pipeline.Tracker._sensor_depth = original


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="check", required=True)
    p = sub.add_parser("smoothness")
    p.add_argument("input", type=Path)
    p = sub.add_parser("fit")
    p.add_argument("input", type=Path)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--transitions", type=int, default=10)
    p.add_argument("--first", type=int, default=0, help="first transition (0-based, in strided frames)")
    p = sub.add_parser("transitions")
    p.add_argument("run", type=Path)
    p.add_argument("--over-deg", type=float, default=2.0, help="count the transitions off by more than this")
    p = sub.add_parser("pnp")
    p.add_argument("input", type=Path)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--resolution", default="160x120")
    p = sub.add_parser("scale-noise")
    p.add_argument("input", type=Path)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--noise-cm", default="0.1,0.2,0.3,0.5,0.89", help="RMS translation noise per transition, cm")
    p.add_argument("--draws", type=int, default=50)
    p = sub.add_parser("depth-bias")
    p.add_argument("input", type=Path, nargs="?", help="an RGB-D dataset with reference poses (or --run)")
    p.add_argument("--run", type=Path, help="a run's frames at its committed poses instead (--stride counts "
                   "its frames; --resolution is the run's)")
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--save", type=Path, help="write the smoothed per-pixel map here (.npy)")
    p = sub.add_parser("corrected-track")
    p.add_argument("correction", type=Path, help="a map written by depth-bias --save")
    p.add_argument("--gain", type=float, default=1.0, help="depth / (1 + gain * map)")
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)  # what follows "--" is rrto-slam track's
    args = ap.parse_args(argv[:cut])
    if args.check == "corrected-track":
        return corrected_track(args.correction, args.gain, argv[cut + 1:])
    if args.check == "smoothness":
        rows = [smoothness(args.input)]
    elif args.check == "fit":
        rows = fit(args.input, args.stride, parse_resolution(args.resolution), args.transitions, args.first)
    elif args.check == "pnp":
        rows = pnp(args.input, args.stride, parse_resolution(args.resolution))
    elif args.check == "depth-bias":
        if (args.input is None) == (args.run is None):
            ap.error("depth-bias: give a dataset or --run, one of the two")
        rows = depth_bias(args.input, args.stride, parse_resolution(args.resolution), args.save, run=args.run)
    elif args.check == "scale-noise":
        rows = scale_noise(args.input, args.stride, [float(v) for v in args.noise_cm.split(",")], args.draws)
    else:
        rows = transitions(args.run, args.over_deg)
    for row in rows:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
