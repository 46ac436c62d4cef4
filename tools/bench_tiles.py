#!/usr/bin/env python3
"""The `cpu` compositor's kernels at several tile sizes: one JSON line per tile size.

Keys: tile, forward_ms, backward_ms, pose_jvp_ms (the forward pass carrying six pose directions, as the solvers'
linearisations do), bin_ms, each the least of --runs calls in each of --rounds rounds that visit the tile sizes in
turn (this machine's speed drifts within a minute, so every size sees the same drift), plus same_image: whether
that size's image and Jacobian equal the first size's to the bit (the tiling decides nothing a pixel shows). The
scene is the local model the tracker would fit to 7-Scenes frame 0 (or a synthetic frame), at its own pose.

    python tools/bench_tiles.py [--width 160 --height 120 --tiles 16,24,32 --runs 15 --rounds 3]
"""

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import rrto_slam  # noqa: E402,F401,I001  (first: sets the OpenMP wait policy before torch loads libgomp)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_render import load_frame  # noqa: E402
from rrto_slam.config import load_config  # noqa: E402
from rrto_slam.depth import fill_invalid, valid_mask  # noqa: E402
from rrto_slam.render import bin_splats  # noqa: E402
from rrto_slam.render.composite_cpu import composite_arrays, composite_backward_arrays, pack_records  # noqa: E402
from rrto_slam.render.projection_cpu import project_cpu  # noqa: E402
from rrto_slam.tracking.local_model import build_local_model  # noqa: E402


def least_ms(fn, runs: int) -> float:
    fn()
    best = float("inf")
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t) * 1000)
    return best


def time_tile(t, rec, means2d, radii, depths, tangents, g_rgb, w, h, runs):
    """One round at tile size ``t``: (image, Jacobian) and each kernel's least time in ms."""
    bins = bin_splats(means2d, radii, depths, w, h, t)
    out = composite_arrays(rec, bins, w, h, tangents)
    trans, last, no_grad = out[2], out[3], np.zeros((h, w))
    return (out[0], out[4]), {
        "bin_ms": least_ms(lambda: bin_splats(means2d, radii, depths, w, h, t), runs),
        "forward_ms": least_ms(lambda: composite_arrays(rec, bins, w, h), runs),
        "backward_ms": least_ms(lambda: composite_backward_arrays(rec, bins, w, h, trans, last, g_rgb, no_grad,
                                                                  no_grad, len(rec)), runs),
        "pose_jvp_ms": least_ms(lambda: composite_arrays(rec, bins, w, h, tangents), runs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--tiles", default="16,24,32")
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    tiles = [int(t) for t in args.tiles.split(",")]
    frame, cam, scene = load_frame(args.width, args.height)
    depth = torch.from_numpy(fill_invalid(frame.depth, valid_mask(frame.depth)))
    cloud = build_local_model(torch.from_numpy(frame.rgb), depth, cam, load_config("default").local).cloud
    with torch.no_grad():
        s = project_cpu(cloud, cam, torch.eye(4))
    f64 = lambda t: np.ascontiguousarray(t.detach().double().numpy())  # noqa: E731
    means2d, depths, radii = f64(s.means2d), f64(s.depths), s.radii.numpy()
    rec = pack_records(means2d, f64(s.conics), f64(s.opacities), f64(s.colors), depths)
    rng = np.random.default_rng(0)
    tangents = np.ascontiguousarray(rng.normal(size=(len(rec), 12)))
    w, h = args.width, args.height
    g_rgb = rng.normal(size=(h, w, 3)) / (h * w)
    times = {t: {"forward_ms": [], "backward_ms": [], "pose_jvp_ms": [], "bin_ms": []} for t in tiles}
    same, first = {}, None
    for _ in range(args.rounds):
        for t in tiles:
            out, measured = time_tile(t, rec, means2d, radii, depths, tangents, g_rgb, w, h, args.runs)
            first = first or out
            same[t] = all(np.array_equal(a, b) for a, b in zip(out, first))
            for key, ms in measured.items():
                times[t][key].append(ms)
    for t in tiles:
        print(json.dumps({"tile": t, **{k: round(min(v), 3) for k, v in times[t].items()}, "same_image": same[t],
                          "width": w, "height": h, "gaussians": len(rec), "scene": scene}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
