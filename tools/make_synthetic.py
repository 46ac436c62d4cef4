#!/usr/bin/env python3
"""Render a procedural textured room along a known camera path, with exact depth and poses.

Writes a TUM RGB-D layout (rgb/, depth/ at factor 5000, rgb.txt, depth.txt, groundtruth.txt), video.mp4,
intrinsics.txt (3x3 K) and scene.json. Deterministic from --seed.

    python tools/make_synthetic.py --out data/synth --frames 60 --width 160 --height 120 --seed 0
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rrto_slam.synthetic import write_sequence  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--motion", choices=("smooth", "jerky"), default="smooth")
    ap.add_argument("--no-video", action="store_true", help="skip video.mp4")
    args = ap.parse_args(argv)
    meta = write_sequence(args.out, args.frames, args.width, args.height, args.seed, args.motion,
                          video=not args.no_video)
    print(json.dumps({"out": str(args.out), **meta}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
