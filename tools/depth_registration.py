"""Measure how a dataset's depth images line up with its colour images, and which registration fits best.

For a 7-Scenes folder: every depth image of a sample of frames is registered to a candidate colour camera (focal
length f, depth-to-colour offset t_x; :class:`rrto_slam.data.registration.DepthRegistration`), and the edges of the
registered inverse depth are correlated with the colour image's edges (normalised cross-correlation of gradient
magnitudes, away from depth holes). A coarse grid, then a fine one around its best; one JSON line per stage:

    python tools/depth_registration.py $DATA/7scenes-redkitchen-dev

The "recorded" line scores the depth as recorded (same pixel grid, no registration) for comparison.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.data import open_source
from rrto_slam.data.registration import DepthRegistration


def _edges(img: np.ndarray) -> np.ndarray:
    img = cv2.GaussianBlur(img.astype(np.float32), (5, 5), 1.5)
    return np.hypot(cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3))


def edge_alignment(depth: np.ndarray, grey: np.ndarray) -> float:
    """Normalised correlation of inverse-depth edges with colour edges, over pixels 3+ px from a depth hole."""
    # registration leaves one-pixel cracks where the depth camera samples more sparsely: close them first
    depth = cv2.morphologyEx(depth, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    e_d = _edges(inv)
    e_d = np.where(cv2.erode((depth > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0, e_d, 0.0)
    e_c = _edges(grey)
    return float((e_d * e_c).sum() / np.sqrt((e_d * e_d).sum() * (e_c * e_c).sum()))


def score(frames, depth_camera, focal: float, tx: float) -> float:
    w, h = depth_camera.width, depth_camera.height
    colour = Intrinsics(focal, focal, depth_camera.cx, depth_camera.cy, w, h)
    reg = DepthRegistration(depth_camera, colour, (tx, 0.0, 0.0))
    return float(np.mean([edge_alignment(reg.warp(d), g) for d, g in frames]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input", type=Path, help="a 7-Scenes folder")
    ap.add_argument("--frames", type=int, default=10, help="frames sampled evenly over the sequence")
    args = ap.parse_args(argv)
    src = open_source(args.input, raw_depth=True)  # depth and intrinsics as recorded
    picks = np.linspace(0, len(src) - 1, args.frames).round().astype(int)
    frames = []
    for k in picks:
        f = src[int(k)]
        frames.append((f.depth, cv2.cvtColor((f.rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)))
    cam = src.intrinsics  # the depth camera's (camera-intrinsics.txt)
    print(json.dumps({"stage": "recorded", "score": round(float(np.mean([edge_alignment(d, g) for d, g in frames])),
                                                          4), "frames": [int(k) for k in picks]}))
    best = None
    for stage, focals, offsets in (("coarse", cam.fx * np.arange(0.86, 1.02, 0.02), np.arange(-0.05, 0.051, 0.01)),
                                   ("fine", None, None)):
        if stage == "fine":
            f0, t0 = best[1], best[2]
            focals, offsets = f0 + np.arange(-6, 7, 2) * cam.fx / 585.0, t0 + np.arange(-0.01, 0.0101, 0.0025)
        results = sorted(((score(frames, cam, float(f), float(t)), float(f), float(t))
                          for f in focals for t in offsets), reverse=True)
        best = results[0]
        print(json.dumps({"stage": stage, "score": round(best[0], 4), "focal": round(best[1], 1),
                          "tx_m": round(best[2], 4), "focal_at_640": round(best[1] * 640 / cam.width, 1),
                          "runner_up": [[round(s, 4), round(f, 1), round(t, 4)] for s, f, t in results[1:4]]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
