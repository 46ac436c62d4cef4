#!/usr/bin/env python3
"""The no-option command on a 1080p video against the same frames at 640 px across: one JSON line.

The generator renders ``--frames`` frames at 1920x1080 (``--speed`` path frames apart, exact poses); each is held
for ``--hold`` frames of a 60 fps video, so that `track`'s automatic stride for a 60 fps video (every 10th frame)
tracks exactly the rendered ones. The same video is written again with every frame resized to 640 px across. Both
are tracked with ``rrto-slam track VIDEO --out RUN`` and no other option, one after the other; printed: each run's
wall time, ATE (Sim(3)) and the camera it found, and the ratio of the wall times.

    python tools/bench_sizes.py --frames 24
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path


def _video(seq: Path, out: Path, width: int | None, fps: float, hold: int) -> tuple[int, int]:
    """``seq``'s frames as a video at ``fps``, each held for ``hold`` frames, resized to ``width`` across (None: as
    rendered); its size."""
    import cv2

    from rrto_slam.data import open_source

    src = open_source(seq)
    w, h = src.intrinsics.width, src.intrinsics.height
    size = (w, h) if width is None else (width, round(h * width / w))
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for k in range(len(src)):
        bgr = cv2.cvtColor((src[k].rgb * 255).round().astype("uint8"), cv2.COLOR_RGB2BGR)
        if width is not None:
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        for _ in range(hold):
            writer.write(bgr)
    writer.release()
    return size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--speed", type=int, default=10)
    ap.add_argument("--hold", type=int, default=10)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--small", type=int, default=640, help="the second video's width")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="render into (and reuse) this folder instead of a temporary one")
    args = ap.parse_args(argv)
    from bench_selfcal import track_with_no_options  # tools/ is the script's own folder

    from rrto_slam.report import evaluate
    from rrto_slam.synthetic import write_sequence

    fps = 60.0
    with tempfile.TemporaryDirectory(prefix="rrto-sizes-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        seq = work / "seq"
        if not (seq / "groundtruth.txt").is_file():  # timestamps k / (fps / hold): the held video's frame k * hold
            write_sequence(seq, frames=args.frames, width=args.width, height=args.height, seed=args.seed,
                           speed=args.speed, fps=fps / args.hold, video=False)
        out = {"frames": args.frames, "rendered": [args.width, args.height]}
        times = {}
        for name, width in (("large", None), ("small", args.small)):
            video = work / f"{name}.mp4"
            size = _video(seq, video, width, fps, args.hold)
            run = work / f"run-{name}"
            doc, seconds = track_with_no_options(video, run)
            times[name] = seconds
            ate = evaluate(run, seq / "groundtruth.txt")["ate_rmse"]
            out[name] = {"video": list(size),
                         "tracked_at": doc["source"]["resolution"], "tracked": doc["frames_tracked"],
                         "seconds": round(seconds, 1), "ate_m": round(ate, 5),
                         "focal_px": (doc.get("bundle") or {}).get("camera", {}).get("fx"),
                         "stages": {k: round(v, 1) for k, v in doc["stage_seconds"].items() if v}}
        out["time_ratio"] = round(times["large"] / times["small"], 3)
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
