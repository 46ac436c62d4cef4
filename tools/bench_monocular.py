#!/usr/bin/env python3
"""Monocular-depth diagnostics behind the README's figures; one JSON line per result.

``pair``: frame 0 and frame K of a synthetic sequence with exact depth and poses, for each optical-flow setting and
essential-matrix estimator: the relative pose's translation-direction and rotation errors and frame 0's depth error
(median / 90th percentile of |d - d_ref| / d_ref after one median scale), with the exact pose as a baseline.

    python tools/bench_monocular.py pair --frames 8 --partner 5 --seed 0

``bundle``: the bundle adjustment stage (``bundle.*`` settings) applied to a finished run's tracked
poses: ATE (Sim(3)) and the step-length ratio of the first and last thirds before and after, without tracking again
(the stage only reads the tracked poses and c_k, so this is the trajectory ``--set bundle.enabled=true`` writes).

    python tools/bench_monocular.py bundle RUN [--gt DATASET] [--set bundle.span=6 ...] [--focal F] [--write OUT.txt]

``colmap-model``: the same solve (``bundle_adjust``'s GTSAM problem, ``bundle.*`` settings) over a COLMAP model's own
tracks and observations (``compare --with-colmap`` keeps it in OUT/colmap/sparse/0), started from COLMAP's poses or
from a run's (``--init``, points re-triangulated there); the frames' timestamps come from RUN's trajectory.txt.

    python tools/bench_monocular.py colmap-model OUT/colmap/sparse/0 RUN --gt DATASET [--init RUN]

``steps``: the ratio of estimated to reference camera-step length over consecutive segments of a run (one scale for
the whole run is free, so it is the ratio's drift that matters), matched by timestamp.

    python tools/bench_monocular.py steps RUN --gt $DATA/7scenes-redkitchen-dev --segment 6

``synthetic``: the generator's monocular scenes (``forward``: forward motion; ``large``: a room three times as
large; ``weak``: walls nearly without texture; ``turns``: hand-held turns; ``deep``: forward motion through the
large room, walls up to 9 m off) rendered at ``--size`` and tracked at ``--track``: the RGB-D folder, then its
video (``--stride 1``, the camera given, no bundle adjustment: the tracker alone) with the feature landmarks and
without. Per run: ATE (Sim(3)) and the scale drift, the largest over the smallest step-length ratio (estimated /
reference) of the three thirds, minus one.

    python tools/bench_monocular.py synthetic [--scenes forward,large,weak,turns,deep] [--frames 30]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np


def _depth_error(depth: np.ndarray, ref: np.ndarray) -> dict:
    v = (depth > 0) & (ref > 0)
    s = np.median(ref[v] / depth[v])
    rel = np.abs(depth[v] * s - ref[v]) / ref[v]
    return {"valid": round(float(v.mean()), 3), "depth_err_median": round(float(np.median(rel)), 4),
            "depth_err_p90": round(float(np.percentile(rel, 90)), 4)}


def cmd_pair(args) -> int:
    from rrto_slam.data import open_source
    from rrto_slam.depth import geometric as G
    from rrto_slam.geometry import rotation_angle
    from rrto_slam.images import gray_u8
    from rrto_slam.synthetic import write_sequence

    with tempfile.TemporaryDirectory() as tmp:
        write_sequence(tmp, frames=args.frames, width=args.width, height=args.height, seed=args.seed, video=False)
        src = open_source(tmp)
        a, b = src[0], src[args.partner]
    cam = src.intrinsics
    true = np.linalg.inv(b.pose_c2w) @ a.pose_c2w  # X_b = true X_a
    t_dir = true[:3, 3] / np.linalg.norm(true[:3, 3])
    dis_medium = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    flows = {"dis-full": G.dense_flow,
             "dis-medium": lambda x, y: dis_medium.calc(gray_u8(x), gray_u8(y), None)}
    estimators = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}
    for fname, flow in flows.items():
        fw, bw = flow(a.rgb, b.rgb), flow(b.rgb, a.rgb)
        mask = G.forward_backward_mask(fw, bw, 1.0)
        exact = G.triangulate_flow(fw, mask, cam, true, 0.5)
        print(json.dumps({"flow": fname, "pose": "exact", **_depth_error(exact.depth, a.depth)}))
        ys, xs = np.nonzero(mask)
        pick = np.random.default_rng(args.seed).choice(len(xs), min(len(xs), 4000), replace=False)
        pa = np.stack([xs[pick], ys[pick]], -1).astype(np.float64)
        pb = pa + fw[ys[pick], xs[pick]]
        for ename, method in estimators.items():
            for thr in args.thresholds:
                e, inl = cv2.findEssentialMat(pa, pb, cam.K, method=method, prob=0.999, threshold=thr)
                _, rot, t, _ = cv2.recoverPose(e[:3], pa, pb, cam.K, mask=inl)
                delta = np.eye(4)
                delta[:3, :3], delta[:3, 3] = rot, t.ravel() / np.linalg.norm(t)
                geo = G.triangulate_flow(fw, mask, cam, delta, 0.5)
                print(json.dumps({
                    "flow": fname, "pose": ename, "threshold_px": thr,
                    "t_dir_err_deg": round(float(np.degrees(np.arccos(np.clip(t_dir @ delta[:3, 3], -1, 1)))), 2),
                    "rot_err_deg": round(float(np.degrees(rotation_angle(rot.T @ true[:3, :3]))), 3),
                    **_depth_error(geo.depth, a.depth)}))
    return 0


def _thirds(est: np.ndarray, ref: np.ndarray) -> list[float]:
    """Estimated / reference step length over the first and the last third of matched poses."""
    step_est = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    step_ref = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    third = max(1, len(step_est) // 3)
    return [round(float(step_est[s].sum() / step_ref[s].sum()), 3) for s in (slice(0, third), slice(-third, None))]


def cmd_bundle(args) -> int:
    import dataclasses
    import time

    from rrto_slam.backend.bundle import bundle_adjust
    from rrto_slam.config import load_config, without_removed
    from rrto_slam.evaluation import ate_rmse
    from rrto_slam.pipeline import read_frames_csv
    from rrto_slam.report import load_reference
    from rrto_slam.run_folder import RunFolder
    from rrto_slam.trajectory import Trajectory

    run = Path(args.run)
    doc = json.loads((run / "run.json").read_text())
    recorded = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in _flat(without_removed(doc["config"]))
                if k.startswith("bundle.")]  # the run's own bundle settings, then --set
    cfg = load_config(None, recorded + list(args.set or []))
    src = RunFolder(run).reopen_source()
    traj = Trajectory.read_tum(run / "trajectory.txt")
    rows = read_frames_csv(run / "frames.csv")
    conf = [float(r["confidence"]) if r.get("confidence") else None for r in rows[1:]]
    native = src.at_width(cfg.bundle.width)
    stamps = native.timestamps
    positions = [int(np.argmin(np.abs(stamps - t))) for t in traj.timestamps]
    t0 = time.perf_counter()
    cam = native.intrinsics
    if args.focal is not None:  # the adjustment's camera only: the tracked poses stay as they were tracked
        cam = dataclasses.replace(cam, fx=args.focal, fy=args.focal)
    res = bundle_adjust((native[p].rgb for p in positions), [np.linalg.inv(p) for p in traj.poses], cam, conf,
                        cfg.bundle, camera_guessed=src.intrinsics_guessed and args.focal is None)
    seconds = time.perf_counter() - t0
    after = traj if res is None else Trajectory(traj.timestamps, np.stack([np.linalg.inv(p) for p in res.poses]))
    if args.write:
        after.write_tum(args.write)
    out = {"run": str(run), "frames": len(traj), "size": list(native.resolution), "seconds": round(seconds, 1),
           **(res.summary() if res is not None else {"applied": False})}
    gt = Path(args.gt) if args.gt else None
    if gt is not None or src.has_poses:
        ref = Trajectory(*(load_reference(gt) if gt is not None else src.reference_poses()))
        for name, t in (("before", traj), ("after", after)):
            e, r = t.associate(ref, args.max_diff)
            out[f"ate_{name}"] = round(ate_rmse(e.poses, r.poses), 5)
            out[f"step_ratio_thirds_{name}"] = _thirds(e.poses, r.poses)
    print(json.dumps(out))
    return 0


def cmd_colmap_model(args) -> int:
    from rrto_slam.backend import bundle as B
    from rrto_slam.camera import Intrinsics
    from rrto_slam.config import BundleConfig
    from rrto_slam.evaluation import ate_rmse
    from rrto_slam.file_interface import pycolmap
    from rrto_slam.report import load_reference
    from rrto_slam.trajectory import Trajectory

    rec = pycolmap.Reconstruction(args.model)
    frame_of = {im.image_id: int(Path(im.name).stem) for im in rec.images.values()}
    (camera,) = rec.cameras.values()
    fx, fy, cx, cy = camera.params[:4]  # PINHOLE, COLMAP's pixel convention
    cam = Intrinsics(fx, fy, cx - 0.5, cy - 0.5, camera.width, camera.height)
    traj = Trajectory.read_tum(Path(args.run) / "trajectory.txt")
    w2c = [np.eye(4) for _ in traj.timestamps]
    for im in rec.images.values():
        w2c[frame_of[im.image_id]][:3] = im.cam_from_world().matrix()
    if args.init:
        w2c = [np.linalg.inv(p) for p in Trajectory.read_tum(Path(args.init) / "trajectory.txt").poses]
    kept = []
    for point in rec.points3D.values():
        obs = sorted((frame_of[e.image_id], e.point2D_idx, np.asarray(rec.images[e.image_id].points2D[e.point2D_idx].xy)
                      - 0.5) for e in point.track.elements)
        uv = np.array([o[2] for o in obs])
        x = B.triangulate(uv, [w2c[f] for f, _, _ in obs], cam) if args.init else np.asarray(point.xyz)
        kept.append(([(f, i) for f, i, _ in obs], uv, x))
    lens = np.array([cam.fx, cam.fy, cam.cx, cam.cy, 0.0, 0.0])
    kept, c2w, _, _ = B.solve_rounds(kept, [np.linalg.inv(p) for p in w2c], lens, [0.9] * (len(w2c) - 1),
                                     BundleConfig())
    ref = Trajectory(*load_reference(Path(args.gt)))
    out = {"model": str(args.model), "tracks": len(kept), "init": args.init or "colmap"}
    for name, poses in (("colmap", [np.linalg.inv(p) for p in w2c] if not args.init else None), ("solved", c2w)):
        if poses is not None:
            e, r = Trajectory(traj.timestamps, np.stack(poses)).associate(ref, args.max_diff)
            out[f"ate_{name}"] = round(ate_rmse(e.poses, r.poses), 5)
    print(json.dumps(out))
    return 0


def _flat(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def cmd_steps(args) -> int:
    from rrto_slam.evaluation import associate_trajectories
    from rrto_slam.file_interface import read_tum_trajectory
    from rrto_slam.report import load_reference

    ts, est = read_tum_trajectory(Path(args.run) / "trajectory.txt")
    ref_ts, ref = load_reference(Path(args.gt))
    est, ref = associate_trajectories(ts, est, ref_ts, ref, args.max_diff)
    step_est = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    step_ref = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    for a in range(0, len(step_est), args.segment):
        b = min(a + args.segment, len(step_est))
        print(json.dumps({"frames": [a, b], "step_ratio": round(float(step_est[a:b].sum() / step_ref[a:b].sum()), 3),
                          "reference_step_m": round(float(step_ref[a:b].mean()), 4)}))
    return 0


SCENES = {"forward": {"motion": "forward"}, "large": {"room": "large"}, "weak": {"texture": "weak"},
          "turns": {"motion": "turns"}, "deep": {"motion": "forward", "room": "large"}}


def scale_drift(est: np.ndarray, ref: np.ndarray) -> float:
    """The largest over the smallest of the three thirds' step-length ratios (estimated / reference), minus one."""
    step_est = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    step_ref = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    thirds = np.array_split(np.arange(len(step_est)), 3)
    ratios = [step_est[t].sum() / max(step_ref[t].sum(), 1e-12) for t in thirds]
    return float(max(ratios) / max(min(ratios), 1e-12) - 1.0)


def cmd_synthetic(args) -> int:
    import subprocess
    import time

    from rrto_slam.evaluation import associate_trajectories, ate_rmse
    from rrto_slam.file_interface import read_tum_trajectory
    from rrto_slam.synthetic import write_sequence

    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes.split(","):
            seq = Path(tmp) / name
            write_sequence(seq, frames=args.frames, width=w, height=h, seed=args.seed, speed=args.speed,
                           **SCENES[name])
            ref_ts, ref = read_tum_trajectory(seq / "groundtruth.txt")
            runs = {"rgbd": (seq, []), "video": (seq / "video.mp4", ["--stride", "1"]),
                    "video-no-landmarks": (seq / "video.mp4", ["--stride", "1", "--set", "landmarks.enabled=false"])}
            for run, (src, extra) in runs.items():
                out = Path(tmp) / f"{name}-{run}"
                t0 = time.perf_counter()
                res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", str(src), "--out", str(out),
                                      "--resolution", args.track, "--set", "bundle.enabled=false", "--no-progress",
                                      *extra], capture_output=True, text=True)
                line = {"scene": name, "run": run, "frames": args.frames, "size": args.size, "track": args.track}
                if res.returncode != 0:
                    print(json.dumps({**line, "error": res.stderr.strip().splitlines()[-1:]}), flush=True)
                    continue
                ts, est = read_tum_trajectory(out / "trajectory.txt")
                e, r = associate_trajectories(ts, est, ref_ts, ref, 0.01)
                print(json.dumps({**line, "ate": round(ate_rmse(e, r), 5), "scale_drift": round(scale_drift(e, r), 4),
                                  "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pair")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--partner", type=int, default=5)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--thresholds", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    p.set_defaults(func=cmd_pair)
    p = sub.add_parser("bundle")
    p.add_argument("run")
    p.add_argument("--gt", default=None, help="reference poses (default: the run's own source)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="bundle.* settings, e.g. bundle.span=6")
    p.add_argument("--write", default=None, help="write the adjusted trajectory (TUM) here")
    p.add_argument("--focal", type=float, default=None, help="the adjustment's focal length (pixels at the feature "
                   "size) in place of the run's")
    p.add_argument("--max-diff", type=float, default=0.01)
    p.set_defaults(func=cmd_bundle)
    p = sub.add_parser("colmap-model")
    p.add_argument("model")
    p.add_argument("run", help="a run over the same frames: its trajectory.txt gives the timestamps")
    p.add_argument("--gt", required=True)
    p.add_argument("--init", default=None, help="start from this run's poses instead of COLMAP's")
    p.add_argument("--max-diff", type=float, default=0.01)
    p.set_defaults(func=cmd_colmap_model)
    p = sub.add_parser("synthetic")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--speed", type=int, default=2, help="path frames per rendered frame (wider baselines)")
    p.add_argument("--size", default="320x240", help="the rendered size (the landmarks' features are found here)")
    p.add_argument("--track", default="160x120")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_synthetic)
    p = sub.add_parser("steps")
    p.add_argument("run")
    p.add_argument("--gt", required=True)
    p.add_argument("--segment", type=int, default=6)
    p.add_argument("--max-diff", type=float, default=0.01)
    p.set_defaults(func=cmd_steps)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
