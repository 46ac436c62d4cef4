#!/usr/bin/env python3
"""Lens distortion end to end: one JSON line per sequence tracked.

The synthetic generator renders one path twice: through a lens (``--distortion``) and through the pinhole camera
the undistortion picks for that lens. Each is tracked at ``--track`` (below the native size, as a camera's frames
are), the lens sequence once undistorted and once with its distortion ignored; keys: sequence, ate_rmse,
rpe_rot_rmse_deg, seconds_per_frame, fx.

    python tools/bench_distortion.py --width 320 --height 240 --track 160x120 --frames 24 \\
        --distortion=-0.25,0.08,0.001,-0.001,0 --config fast --variant rrto
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rrto_slam.camera import Undistortion, parse_distortion  # noqa: E402
from rrto_slam.config import load_config  # noqa: E402
from rrto_slam.data import open_source, parse_resolution  # noqa: E402
from rrto_slam.evaluation import evaluate_frames  # noqa: E402
from rrto_slam.pipeline import track_sequence  # noqa: E402
from rrto_slam.synthetic import default_intrinsics, write_sequence  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--track", default="160x120", help="tracking resolution WxH")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--distortion", default="-0.25,0.08,0.001,-0.001,0")
    ap.add_argument("--config", default="fast")
    ap.add_argument("--variant", default="rrto")
    ap.add_argument("--runs", default="pinhole,lens,ignored", help="which of pinhole, lens, ignored to track")
    args = ap.parse_args(argv)
    lens = parse_distortion(args.distortion)
    cfg = load_config(args.config, variant=args.variant)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_sequence(tmp / "lens", args.frames, args.width, args.height, args.seed, video=False, distortion=lens)
        pinhole = Undistortion(default_intrinsics(args.width, args.height), lens).camera
        write_sequence(tmp / "pinhole", args.frames, args.width, args.height, args.seed, video=False, camera=pinhole)
        runs = {"pinhole": ("pinhole", {}), "lens": ("lens", {}), "ignored": ("lens", {"distortion": ()})}
        for name in args.runs.split(","):
            folder, options = runs[name]
            src = open_source(tmp / folder, resolution=parse_resolution(args.track), **options)
            res = track_sequence(src, cfg, None, progress=False)
            m = evaluate_frames(res.poses_c2w, res.gt_c2w)
            print(json.dumps({"sequence": name, "ate_rmse": m["ate_rmse"], "rpe_rot_rmse_deg": m["rpe_rot_rmse_deg"],
                              "seconds_per_frame": res.summary["seconds_per_frame"], "fx": src.intrinsics.fx,
                              "native": [args.width, args.height], "track": args.track, "distortion": list(lens),
                              "variant": args.variant, "config": args.config}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
