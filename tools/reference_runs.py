#!/usr/bin/env python3
"""Reference runs: record the trajectories of a few fixed commands, and check later code against the record.

Before code is moved (a refactor that must not change behaviour), ``record`` tracks each reference command in a
fresh process and stores its trajectory and ATE in ``tools/reference_runs.json``; after the move, ``check`` tracks
them again and compares. A run without feature matching must equal its record to 1e-9 in every pose
entry (tracking is deterministic on the CPU); a run through a feature matcher, whose matches can move the last digit
from run to run, must keep its ATE within 1 %. One JSON line per run; ``check`` exits 1 when any run differs.

    python tools/reference_runs.py record --data $DATA [--only NAME ...]
    python tools/reference_runs.py check --data $DATA [--only NAME ...]

``--data`` is the folder holding ``7scenes-redkitchen-dev`` (runs that need it are skipped, with a line saying so,
where it is missing). Synthetic inputs come from the project's generator, written into a temporary folder.
Records are of one machine: floating-point reductions can differ between processors, so record and check on the
same kind of machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RECORDS = Path(__file__).with_name("reference_runs.json")
POSE_TOL = 1e-9
ATE_TOL = 0.01  # relative, for runs through a feature matcher

# name: (input: "synth-rgbd" | "synth-video" | "7scenes", track flags, goes through a feature matcher)
RUNS = {
    "synthetic-rgbd": ("synth-rgbd", ["--max-frames", "20"], False),
    "7scenes-rgbd": ("7scenes", ["--stride", "5", "--resolution", "160x120"], False),
    "7scenes-photometric": ("7scenes", ["--stride", "5", "--resolution", "160x120", "--variant", "photometric"],
                            False),
    "7scenes-rrto": ("7scenes", ["--stride", "5", "--resolution", "160x120", "--variant", "rrto"], False),
    "synthetic-video": ("synth-video", ["--stride", "1"], True),
}


def _inputs(scratch: Path, data: Path | None) -> dict[str, Path | None]:
    from rrto_slam.synthetic import write_sequence

    synth = scratch / "synth"
    write_sequence(synth, frames=20, width=80, height=60, seed=3, motion="smooth")
    video = scratch / "synth-video"
    write_sequence(video, frames=24, width=160, height=120, seed=0, speed=2)
    seven = data / "7scenes-redkitchen-dev" if data is not None else None
    return {"synth-rgbd": synth, "synth-video": video / "video.mp4",
            "7scenes": seven if seven is not None and seven.is_dir() else None}


def _reference(source: Path) -> Path | None:
    """The reference poses of a video the generator wrote (its folder's groundtruth.txt): a video has none."""
    gt = source.parent / "groundtruth.txt"
    return gt if source.is_file() and gt.is_file() else None


def _track(source: Path, flags: list[str], out: Path) -> dict:
    from rrto_slam.report import evaluate

    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", str(source), "--out", str(out),
                          "--no-progress", *flags], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"reference run failed ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}")
    rows = [ln.split() for ln in (out / "trajectory.txt").read_text().splitlines() if not ln.startswith("#")]
    ate = evaluate(out, _reference(source))["ate_rmse"]
    return {"flags": flags, "trajectory": [[float(v) for v in r] for r in rows], "ate_rmse": ate,
            "seconds": round(time.perf_counter() - t0, 1)}


def _compare(name: str, got: dict, want: dict, matcher: bool) -> dict:
    a, b = np.asarray(got["trajectory"]), np.asarray(want["trajectory"])
    out = {"run": name, "ate_rmse": got["ate_rmse"], "recorded_ate_rmse": want["ate_rmse"]}
    if a.shape != b.shape:
        return {**out, "ok": False, "why": f"{len(a)} poses against {len(b)} recorded"}
    out["max_abs_diff"] = float(np.abs(a - b).max()) if a.size else 0.0
    if matcher:
        rel = abs(got["ate_rmse"] - want["ate_rmse"]) / max(want["ate_rmse"], 1e-12)
        return {**out, "ate_relative_diff": rel, "ok": rel <= ATE_TOL}
    return {**out, "ok": out["max_abs_diff"] <= POSE_TOL}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=("record", "check"))
    ap.add_argument("--data", type=Path, default=None, help="the folder holding 7scenes-redkitchen-dev")
    ap.add_argument("--only", action="append", choices=tuple(RUNS), help="these runs only (repeatable)")
    args = ap.parse_args()
    records = json.loads(RECORDS.read_text()) if RECORDS.is_file() else {}
    failed = False
    with tempfile.TemporaryDirectory(prefix="rrto-reference-") as scratch:
        inputs = _inputs(Path(scratch), args.data)
        for name in args.only or RUNS:
            kind, flags, matcher = RUNS[name]
            source = inputs[kind]
            if source is None:
                print(json.dumps({"run": name, "skipped": f"no {kind} data (give --data)"}), flush=True)
                continue
            if args.action == "check" and name not in records:
                print(json.dumps({"run": name, "skipped": "no record (run `record` first)"}), flush=True)
                continue
            got = _track(source, flags, Path(scratch) / "runs" / name)
            if args.action == "record":
                records[name] = got
                RECORDS.write_text(json.dumps(records, indent=1) + "\n")
                print(json.dumps({"run": name, "recorded": len(got["trajectory"]), "ate_rmse": got["ate_rmse"],
                                  "seconds": got["seconds"]}), flush=True)
            else:
                line = _compare(name, got, records[name], matcher)
                failed |= not line["ok"]
                print(json.dumps({**line, "seconds": got["seconds"]}), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
