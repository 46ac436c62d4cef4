#!/usr/bin/env python3
"""Loop closure benchmarks; one JSON line per run.

Each scene is tracked twice with the same flags (rrto-graph), loop closure on (``--set loops.enabled=true``, as
``--variant rrto-graph-loops`` has it) and off (the default): ATE (Sim(3)), and of the loop edges run.json lists,
how many were accepted, rejected, and false (an accepted edge whose measured relative pose is off the reference's
by more than 5 cm or 2 degrees).

Scenes: ``loop``: the generator's closed loop (``synth --motion loop``, weak texture: walls nearly flat), ``--frames``
frames (209 a lap); ``trap``: the mirrored room (every view has a twin half a turn away), half a lap (no true loop);
``rpy``: TUM freiburg1_rpy dev (``--data``), stride 5; ``7scenes``: 7-Scenes redkitchen dev, stride 5.

    python tools/bench_loops.py --scenes loop,trap,rpy,7scenes --data DATA [--frames 400] [--resolution 160x120]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FALSE_M, FALSE_DEG = 0.05, 2.0  # a loop edge farther than this from the reference's relative pose is false


def _false_edges(result, edges: list[dict]) -> int:
    """Accepted edges (keyframe indices) whose measured relative pose is off the reference's."""
    from rrto_slam.geometry import rotation_angle

    keys = [i for i, is_key in enumerate(result.keyframes) if is_key]
    ref = result.gt_c2w
    false = 0
    for edge in edges:
        a, b = keys[edge["from"]], keys[edge["to"]]
        if ref[a] is None or ref[b] is None:
            continue
        truth = np.linalg.inv(ref[b]) @ ref[a]  # Delta_{a->b}, world-to-camera
        d = np.asarray(edge["delta"]) @ np.linalg.inv(truth)
        false += bool(np.linalg.norm(d[:3, 3]) > FALSE_M or np.degrees(rotation_angle(d[:3, :3])) > FALSE_DEG)
    return false


def _track(source: Path, out: Path, stride: int, resolution: str, overrides: list[str]) -> dict:
    from rrto_slam import api

    t0 = time.perf_counter()
    result = api.track(source, out, overrides=overrides, progress=False, overwrite=True, stride=stride,
                       resolution=resolution)
    seconds = time.perf_counter() - t0
    summary = result.summary
    loops = summary.get("loops") or {"accepted": 0, "rejected": 0, "edges": []}
    return {"ate": round(summary["ate_rmse"], 5), "accepted": loops["accepted"], "rejected": loops["rejected"],
            "false": _false_edges(result, loops["edges"]), "seconds": round(seconds, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="loop,trap,rpy,7scenes")
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--frames", type=int, default=400, help="frames of the synthetic loop")
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more settings, both runs")
    args = ap.parse_args(argv)
    logging.getLogger("rrto_slam").setLevel(logging.WARNING)
    w, h = (int(v) for v in args.resolution.split("x"))
    from rrto_slam.synthetic import write_sequence

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for scene in args.scenes.split(","):
            if scene in ("loop", "trap"):
                seq = tmp / scene
                if scene == "loop":
                    write_sequence(seq, frames=args.frames, width=w, height=h, motion="loop", texture="weak",
                                   video=False)
                else:
                    write_sequence(seq, frames=105, width=w, height=h, motion="loop", texture="mirrored", video=False)
                source, stride = seq, 1
            else:
                name = {"rpy": "rgbd_dataset_freiburg1_rpy-dev", "7scenes": "7scenes-redkitchen-dev"}[scene]
                source = args.data / name
                if not source.is_dir():
                    print(json.dumps({"scene": scene, "skipped": f"{source} not found"}), flush=True)
                    continue
                stride = 5
            for loops in (True, False):
                out = tmp / f"{scene}-{'loops' if loops else 'no-loops'}"
                overrides = [*args.set, f"loops.enabled={'true' if loops else 'false'}"]
                res = _track(source, out, stride, args.resolution, overrides)
                print(json.dumps({"scene": scene, "loops": loops, **res, "stride": stride,
                                  "resolution": args.resolution, "set": overrides}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
