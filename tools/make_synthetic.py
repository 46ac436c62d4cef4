#!/usr/bin/env python3
"""Render a procedural textured room along a known camera path, with exact depth and poses.

Writes a TUM RGB-D layout (rgb/, depth/ at factor 5000, rgb.txt, depth.txt, groundtruth.txt), video.mp4 (with
video.intrinsics.txt beside it), intrinsics.txt (3x3 K) and scene.json. Deterministic from --seed. The same as
`rrto-slam synth`:

    python tools/make_synthetic.py --out data/synth --frames 60 --width 160 --height 120 --seed 0 [--motion jerky]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rrto_slam.cli import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(["synth", *sys.argv[1:]]))
