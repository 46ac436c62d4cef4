#!/usr/bin/env python3
"""Rasteriser benchmark: one JSON line per backend.

Keys: backend, width, height, gaussians, forward_ms, forward_backward_ms (medians over --runs after warm-up),
compile_s (first-call cost: Numba compilation or cache load, CUDA context...). The scene is one Gaussian per
pixel lifted from a real 7-Scenes frame (../shared/data) when present, else from a synthetic frame; a
backend that cannot run here prints a line with "skipped" and the reason.

    python tools/bench_render.py [--width 160 --height 120 --runs 10 --backends torch,cpu,gsplat]
"""

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from rrto_slam.data import open_source  # noqa: E402
from rrto_slam.depth import fill_invalid  # noqa: E402
from rrto_slam.render import gsplat_available, render  # noqa: E402
from rrto_slam.render.gaussians import lift_rgbd  # noqa: E402

SEVEN_SCENES = ROOT.parent / "shared" / "data" / "7scenes-redkitchen-dev"


def load_frame(width, height):
    if (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        src = open_source(SEVEN_SCENES, resolution=(width, height))
        return src[0], src.intrinsics, "7scenes-redkitchen frame 0"
    from rrto_slam.synthetic import write_sequence

    tmp = Path(tempfile.mkdtemp())
    write_sequence(tmp, frames=2, width=width, height=height, seed=0, video=False)
    src = open_source(tmp)
    return src[0], src.intrinsics, "synthetic frame 0"


def bench(backend, cloud, cam, target, runs):
    pose = torch.eye(4, device=cloud.means.device)
    sync = torch.cuda.synchronize if cloud.means.device.type == "cuda" else (lambda: None)

    def fwd():
        with torch.no_grad():
            render(cloud, cam, pose, backend=backend)
        sync()

    def fwd_bwd():
        out = render(cloud, cam, pose, backend=backend)
        ((out.rgb - target).abs().mean() + out.depth.mean() * 1e-3).backward()
        sync()

    t0 = time.perf_counter()
    fwd_bwd()
    compile_s = time.perf_counter() - t0
    for _ in range(2):
        fwd_bwd()
    times = {}
    for name, fn in (("forward_ms", fwd), ("forward_backward_ms", fwd_bwd)):
        samples = []
        for _ in range(runs):
            t = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t) * 1000)
        times[name] = round(statistics.median(samples), 3)
    return compile_s, times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--backends", default="torch,cpu,gsplat")
    args = ap.parse_args(argv)
    frame, cam, scene = load_frame(args.width, args.height)
    for backend in args.backends.split(","):
        base = {"backend": backend, "width": args.width, "height": args.height, "scene": scene}
        device = "cuda" if backend == "gsplat" else "cpu"
        if backend == "gsplat" and not gsplat_available():
            print(json.dumps({**base, "skipped": "gsplat or a CUDA device is not available"}), flush=True)
            continue
        rgb = torch.from_numpy(frame.rgb).to(device)
        depth = torch.from_numpy(fill_invalid(frame.depth)).to(device)
        cloud = lift_rgbd(rgb, depth, cam)
        cloud.requires_grad_(True)
        compile_s, times = bench(backend, cloud, cam, rgb, args.runs)
        print(json.dumps({**base, "gaussians": len(cloud), **times, "compile_s": round(compile_s, 3),
                          "threads": torch.get_num_threads()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
