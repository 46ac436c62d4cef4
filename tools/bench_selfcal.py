#!/usr/bin/env python3
"""Self-calibration on synthetic videos of known focal length: one JSON line per field of view.

For each field of view, the generator renders a video (``--width`` x ``--height``, ``--frames`` frames at 30 fps)
with exact poses; it is tracked twice with ``rrto-slam track VIDEO --out RUN`` and no other option: once with its
intrinsics file hidden (the camera estimated from the first frames, refined by the bundle adjustment) and once with
it beside the video (the calibrated run). Printed: the true focal length, the first estimate, the bundle's, their
errors, and both runs' ATE (Sim(3)) with their ratio.

    python tools/bench_selfcal.py --fov 40 60 90
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def track_with_no_options(video: Path, out: Path) -> tuple[dict, float]:
    """``rrto-slam track VIDEO --out OUT`` and nothing else, in a new process: (run.json, wall seconds)."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", str(video), "--out", str(out),
                          "--no-progress"], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"track failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads((out / "run.json").read_text()), time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fov", type=float, nargs="+", default=[40.0, 60.0, 90.0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from rrto_slam.report import evaluate
    from rrto_slam.synthetic import write_sequence

    for fov in args.fov:
        with tempfile.TemporaryDirectory(prefix="rrto-selfcal-") as tmp:
            tmp = Path(tmp)
            meta = write_sequence(tmp / "seq", frames=args.frames, width=args.width, height=args.height,
                                  seed=args.seed, fov_deg=fov)
            bare = tmp / "bare" / "video.mp4"
            bare.parent.mkdir()
            shutil.copy(tmp / "seq" / "video.mp4", bare)
            gt = tmp / "seq" / "groundtruth.txt"
            est, t_est = track_with_no_options(bare, tmp / "estimated")
            cal, t_cal = track_with_no_options(tmp / "seq" / "video.mp4", tmp / "calibrated")
            ate_est = evaluate(tmp / "estimated", gt)["ate_rmse"]
            ate_cal = evaluate(tmp / "calibrated", gt)["ate_rmse"]
            true = meta["intrinsics"][0]
            first = est["source"]["camera"].get("focal_px")
            final = est["bundle"]["camera"]["fx"] * args.width / est["bundle"]["size"][0]
            print(json.dumps({
                "fov_deg": fov, "size": [args.width, args.height], "frames": args.frames,
                "focal_true_px": round(true, 2), "focal_first_px": first, "focal_px": round(final, 2),
                "focal_first_err": round(first / true - 1, 4) if first else None,
                "focal_err": round(final / true - 1, 4), "ate_estimated_m": round(ate_est, 5),
                "ate_calibrated_m": round(ate_cal, 5), "ate_ratio": round(ate_est / ate_cal, 3),
                "seconds": [round(t_est, 1), round(t_cal, 1)]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
