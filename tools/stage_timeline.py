#!/usr/bin/env python3
"""Where a run's threads spend the wall clock: `rrto-slam track` in this process, every stage timed on the thread
it ran on, then one JSON line.

    python tools/stage_timeline.py $DATA/7scenes-redkitchen-dev --stride 5 --resolution 160x120

The arguments are `track`'s (an `--out` in a temporary folder is added when none is given). Over the frames after
the first three (compilation and the first frames' set-up left out): `wall_s`, the share of it the loop spends
outside `Tracker.step` (`outside_step`: reading frames and the progress bar), and per thread the share each stage
kept it busy (`busy`: their sum). With `overlap_stages` the main thread tracks, maps and refines the window while the
second (`rrto-beside`) fits the local model and runs the backward solve; a third reads the next frame. A share below
one on a thread is time it waited; the kernels inside a stage use both cores, so the shares say which thread a
frame waits on, not how busy the cores were (`/proc` or `time` tell that).
"""

import contextlib
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rrto_slam  # noqa: E402,F401,I001  (first: sets the OpenMP wait policy before torch loads libgomp)
import rrto_slam.pipeline as pipeline  # noqa: E402
from rrto_slam.cli import main as rrto_main  # noqa: E402

SKIP = 3  # frames left out at the start


def timeline(argv: list[str]) -> dict:
    log: list[tuple[str, str, float, float]] = []

    @contextlib.contextmanager
    def timed(self, stage):
        t = time.perf_counter()
        try:
            yield
        finally:
            end = time.perf_counter()
            self.timings[stage] += end - t
            log.append((threading.current_thread().name, stage, t, end))

    step = pipeline.Tracker.step

    def timed_step(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return step(self, *args, **kwargs)
        finally:
            log.append((threading.current_thread().name, "step", t, time.perf_counter()))

    pipeline.Tracker._timed, pipeline.Tracker.step = timed, timed_step
    with tempfile.TemporaryDirectory() as tmp:
        args = list(argv) if "--out" in argv else list(argv) + ["--out", str(Path(tmp) / "run")]
        rc = rrto_main(["track"] + args + ["--no-progress"])
    if rc != 0:
        raise SystemExit(rc)
    steps = [(s, e) for _, stage, s, e in log if stage == "step"][SKIP:]
    if not steps:
        raise SystemExit(f"fewer than {SKIP + 1} frames tracked: nothing to time")
    t0, t1 = steps[0][0], steps[-1][1]
    wall = t1 - t0
    threads: dict[str, dict[str, float]] = {}
    for name, stage, s, e in log:
        if stage != "step" and s >= t0 and e <= t1:
            shares = threads.setdefault(name.rsplit("_", 1)[0], {})
            shares[stage] = shares.get(stage, 0.0) + (e - s) / wall
    return {"frames_timed": len(steps), "wall_s": round(wall, 3),
            "outside_step": round(1 - sum(e - s for s, e in steps) / wall, 4),
            "threads": {name: {"busy": round(sum(v.values()), 4), **{k: round(v, 4) for k, v in sorted(v.items())}}
                        for name, v in sorted(threads.items())}}


if __name__ == "__main__":
    print(json.dumps(timeline(sys.argv[1:])))
