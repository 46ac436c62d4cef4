#!/usr/bin/env python3
"""Refinement benchmark: `rrto-slam refine` for a few iterations at each resolution, one JSON line each.

Keys: resolution, gaussians (the starting model's), iterations, seconds_per_iteration (training only),
setup_seconds (the starting model: reading and lifting the frames), wall_seconds (the whole command), peak_rss_mb
(each resolution runs in a process of its own), lift_stride. Held-out views are not scored (that is `refine`'s own
job). RUN is a finished tracking run; without it the benchmark tracks the synthetic generator's sequence first.

    python tools/bench_refine.py RUN --resolutions 160x120,640x480 --iters 20
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, help="a finished run folder (default: a synthetic one, tracked here)")
    ap.add_argument("--resolutions", default="160x120,640x480")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], help="refine.KEY=VALUE for every resolution")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="rrto-bench-refine-"))
    run = args.run
    if run is None:
        seq, run = tmp / "seq", tmp / "run"
        subprocess.run([sys.executable, "-m", "rrto_slam.cli", "synth", "--out", str(seq), "--frames", "16",
                        "--width", "320", "--height", "240", "--no-video"], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", str(seq), "--out", str(run), "--resolution",
                        "160x120", "--config", "fast", "--no-progress"], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
    for res in args.resolutions.split(","):
        out = tmp / f"refined-{res}"
        sets = [x for s in ["refine.checkpoint_every=0", "refine.score_views=false", *args.set] for x in ("--set", s)]
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-m", "rrto_slam.cli", "refine", str(run), "--out", str(out), "--resolution",
                        res, "--iters", str(args.iters), "--no-progress", *sets], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        wall = time.monotonic() - t0
        r = json.loads((out / "run.json").read_text())["refine"]
        start = r["start"]
        print(json.dumps({"resolution": res, "gaussians": start["gaussians"], "iterations": r["iterations_done"],
                          "seconds_per_iteration": round(r["seconds_per_iteration"], 3),
                          "setup_seconds": start["seconds"], "wall_seconds": round(wall, 1),
                          "peak_rss_mb": round(r["peak_rss_mb"]), "lift_stride": start.get("lift_stride")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
