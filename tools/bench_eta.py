#!/usr/bin/env python3
"""The progress bar's ETA against the true remaining time: one JSON line per input.

``rrto-slam track INPUT --out RUN`` runs with its progress bar on (and any further options after ``--``); each bar
update is timestamped as it arrives, and after ``--after`` tracked frames (the first frame's compile time is left
out of the bar's rate) the ETA the bar shows is compared with the time the command then really took to finish,
the bundle adjustment included.

    python tools/bench_eta.py kitchen.mp4 --after 10
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BAR = re.compile(r"\| *(\d+)/(\d+) \[([\d:]+)<([\d:?]+),")


def _seconds(text: str) -> float | None:
    if "?" in text:
        return None
    parts = [int(p) for p in text.split(":")]
    return float(sum(p * 60**i for i, p in enumerate(reversed(parts))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--after", type=int, default=10, help="tracked frames before the ETA is read")
    ap.add_argument("--options", default="", help="further track options, e.g. '--stride 5'")
    args = ap.parse_args(argv)
    for inp in args.inputs:
        with tempfile.TemporaryDirectory(prefix="rrto-eta-") as tmp:
            cmd = [sys.executable, "-m", "rrto_slam.cli", "track", inp, "--out", str(Path(tmp) / "run"),
                   *args.options.split()]
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, bufsize=1,
                                    env={**os.environ, "COLUMNS": "200"})
            seen, buf = None, ""
            while True:
                ch = proc.stderr.read(1)
                if not ch:
                    break
                if ch in "\r\n":
                    m = BAR.search(buf)
                    if m and seen is None and int(m.group(1)) >= args.after + 1:  # frame 1 plus `after` more
                        seen = (time.perf_counter(), int(m.group(1)), int(m.group(2)), _seconds(m.group(4)))
                    buf = ""
                else:
                    buf += ch
            proc.wait()
            t_end = time.perf_counter()
            if proc.returncode != 0 or seen is None:
                raise SystemExit(f"{inp}: track failed or showed no bar past {args.after} frames")
            t_seen, n, total, eta = seen
            doc = json.loads((Path(tmp) / "run" / "run.json").read_text())
            true_left = max(round(t_end - t_seen, 1), 0.1)  # the error is of the two figures as printed
            print(json.dumps({"input": inp, "frames": total, "at_frame": n, "eta_s": eta,
                              "true_remaining_s": true_left,
                              "error": round((eta - true_left) / true_left, 3) if eta is not None else None,
                              "bundle_s": round(doc["stage_seconds"].get("bundle", 0.0), 1),
                              "total_s": round(t_end - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
