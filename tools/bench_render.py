#!/usr/bin/env python3
"""Rasteriser benchmark: one JSON line per backend.

Keys: backend, width, height, gaussians, forward_ms, forward_backward_ms (medians over --runs after warm-up),
compile_s (first-call cost: Numba compilation or cache load, CUDA context...). The scene is one Gaussian per
pixel lifted from a real 7-Scenes frame ($DATA) when present, else from a synthetic frame; a
backend that cannot run here prints a line with "skipped" and the reason.

    python tools/bench_render.py [--width 160 --height 120 --runs 10 --backends torch,cpu,gsplat]
    python tools/bench_render.py --backends cpu --background-load 1   # cores shared with a competing process

``--background-load N`` starts N processes that render the same scene forward and backward in a loop (a second
tracking run on the machine, as far as the cores are concerned) for the whole benchmark; each line then carries
``background_load: N``. Compare with a line measured without it in the same session.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rrto_slam  # noqa: E402,F401,I001  (first: sets the OpenMP wait policy before torch loads libgomp)
import numba  # noqa: E402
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


def load_loop(width, height):
    """The competing process of --background-load: cpu renders with backward, until killed."""
    frame, cam, _ = load_frame(width, height)
    rgb = torch.from_numpy(frame.rgb)
    cloud = lift_rgbd(rgb, torch.from_numpy(fill_invalid(frame.depth)), cam)
    cloud.requires_grad_(True)
    pose = torch.eye(4)
    while True:
        out = render(cloud, cam, pose, backend="cpu")
        (out.rgb - rgb).abs().mean().backward()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--backends", default="torch,cpu,gsplat")
    ap.add_argument("--background-load", type=int, default=0, metavar="N",
                    help="competing processes rendering in a loop while the benchmark runs")
    ap.add_argument("--load-loop", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.load_loop:
        load_loop(args.width, args.height)
        return 0
    loaders = [subprocess.Popen([sys.executable, __file__, "--load-loop", "--width", str(args.width), "--height",
                                 str(args.height)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
               for _ in range(args.background_load)]
    try:
        if loaders:
            time.sleep(5)  # let them start rendering
        run(args)
    finally:
        for p in loaders:
            p.kill()
            p.wait()
    return 0


def run(args):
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
                          "torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads(),
                          "background_load": args.background_load,
                          "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
