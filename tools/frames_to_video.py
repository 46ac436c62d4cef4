#!/usr/bin/env python3
"""Write the colour frames of a dataset folder as an mp4 video (MPEG-4 Part 2, 'mp4v'), to track it as a bare video.

Reads any input `rrto-slam` recognises (7-Scenes, TUM RGB-D, COLMAP, image folder) at its native size, frames
FIRST..LAST (inclusive, in the source's order), and writes them at FPS. Nothing else travels with the video: no
depth, no poses, no intrinsics, so tracking it exercises the monocular path. Prints one JSON line.

    python tools/frames_to_video.py $DATA/7scenes-redkitchen-dev /tmp/redkitchen.mp4 --first 0 --last 299
    rrto-slam track /tmp/redkitchen.mp4 --stride 5 --resolution 160x120 --intrinsics 146.25,146.25,80,60 --out RUN
    rrto-slam eval RUN --gt $DATA/7scenes-redkitchen-dev
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def write_video(input_path: Path, out: Path, first: int = 0, last: int | None = None, fps: float = 30.0) -> dict:
    from rrto_slam.data import open_source

    src = open_source(input_path)
    last = len(src) - 1 if last is None else min(last, len(src) - 1)
    if not 0 <= first <= last:
        raise SystemExit(f"frames_to_video: no frames in {first}..{last} (the source has {len(src)})")
    w, h = src.resolution
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise SystemExit(f"frames_to_video: OpenCV cannot write {out}")
    for k in range(first, last + 1):
        rgb = (src[k].rgb * 255 + 0.5).astype(np.uint8)
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    tmp.replace(out)
    return {"video": str(out), "frames": last - first + 1, "first": first, "last": last, "fps": fps,
            "size": [w, h], "source": str(input_path)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--last", type=int, default=None, help="last frame, inclusive (default: the source's last)")
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args(argv)
    print(json.dumps(write_video(args.input, args.out, args.first, args.last, args.fps)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
