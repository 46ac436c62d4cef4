#!/usr/bin/env python3
"""The parts of a render and of a tracker linearisation, compiled against the PyTorch reference code.

One JSON line per part: part, kernels (compiled / reference), ms (median of --runs after warm-up), plus the scene.
The scene is the one of tools/bench_render.py (one Gaussian per pixel of 7-Scenes frame 0, or a synthetic frame),
lifted at half the pixel footprint as the local model is; the linearisation is taken a small step off its pose.

    python tools/bench_stages.py [--width 160 --height 120 --runs 20]
"""

import argparse
import json
import statistics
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
from rrto_slam.backend.window import _Consistency, consistency_loss  # noqa: E402
from rrto_slam.config import load_config  # noqa: E402
from rrto_slam.depth import fill_invalid, valid_mask  # noqa: E402
from rrto_slam.geometry import se3_exp  # noqa: E402
from rrto_slam.losses import photometric_loss  # noqa: E402
from rrto_slam.render import DEFAULT_TILE_SIZE, bin_splats, project, render  # noqa: E402
from rrto_slam.render.composite import depth_order  # noqa: E402
from rrto_slam.render.composite_cpu import _pack  # noqa: E402
from rrto_slam.render.gaussians import lift_rgbd  # noqa: E402
from rrto_slam.render.projection_cpu import project_cpu  # noqa: E402
from rrto_slam.tracking.pose import AlignmentLevel, _pool, fd_steps, turned_fits, turned_starts  # noqa: E402
from rrto_slam.tracking.local_model import build_local_model  # noqa: E402


def timed(fn, runs):
    fn()
    samples = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1000)
    return round(statistics.median(samples), 3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args(argv)
    frame, cam, scene = load_frame(args.width, args.height)
    rgb = torch.from_numpy(frame.rgb)
    depth = frame.depth
    cloud = lift_rgbd(rgb, torch.from_numpy(fill_invalid(depth, valid_mask(depth))), cam, scale_factor=0.5)
    pose = torch.eye(4)
    cfg = load_config("default").tracking
    base = {"scene": scene, "width": args.width, "height": args.height, "gaussians": len(cloud)}

    def emit(part, kernels, ms, **extra):
        print(json.dumps({"part": part, "kernels": kernels, "ms": ms, **extra, **base}), flush=True)

    with torch.no_grad():
        emit("project", "reference", timed(lambda: project(cloud, cam, pose), args.runs))
        emit("project", "compiled", timed(lambda: project_cpu(cloud, cam, pose), args.runs))
        s = project_cpu(cloud, cam, pose)
        m2, radii, z = s.means2d.numpy(), s.radii.numpy(), s.depths.numpy()
        emit("depth order", "reference", timed(lambda: np.argsort(z, kind="stable"), args.runs))
        emit("depth order", "compiled", timed(lambda: depth_order(z.astype(np.float32)), args.runs))
        emit("bin", "compiled", timed(lambda: bin_splats(m2, radii, z, cam.width, cam.height, DEFAULT_TILE_SIZE["cpu"]),
                                      args.runs))
        emit("pack", "compiled", timed(lambda: _pack(s.means2d, s.conics, s.opacities, s.colors, s.depths),
                                       args.runs))
    grad_cloud = cloud.clone().requires_grad_(True, names=("colors", "opacity_logits", "log_scales"))

    def fit_step(compiled: bool):
        out = render(grad_cloud, cam, pose, backend="cpu", compiled=compiled)
        (out.rgb - rgb).abs().mean().backward()

    with torch.no_grad():  # the mapping's replay loss, on a render against the frame
        image = render(cloud, cam, se3_exp(torch.tensor([0.01, 0.0, 0.0, 0.0, 0.01, 0.0])), backend="cpu").rgb
    image.requires_grad_(True)

    # linearised a small step away from the frame's own pose, against the frame itself
    steps = fd_steps(cfg, float(torch.from_numpy(depth)[torch.from_numpy(depth) > 0].median()))
    delta = se3_exp(torch.tensor([0.005, -0.003, 0.002, 0.01, 0.0, -0.01], dtype=torch.float64))
    with torch.no_grad():  # the gaze search's pre-selection: the default's 24 turns, at its coarsest level
        at_pose = render(cloud, cam, pose, backend="cpu")
    turns = torch.stack([c[:3, :3] for c in turned_starts(pose.double(), cfg.start_search_deg)])
    coarse_target = _pool(rgb, 4)
    for kernels in ("reference", "compiled"):
        on = kernels == "compiled"
        level = AlignmentLevel(cloud, cam, rgb, torch.from_numpy(depth), 1, cfg, "cpu", compiled=on)
        with torch.no_grad():
            emit("render", kernels,
                 timed(lambda on=on: render(cloud, cam, pose, backend="cpu", compiled=on), args.runs))
        emit("render + backward (local fit step)", kernels, timed(lambda on=on: fit_step(on), args.runs))
        emit("L1 + SSIM loss, forward + backward", kernels,
             timed(lambda on=on: photometric_loss(image, rgb, 0.2, compiled=on).backward(), args.runs))
        with torch.no_grad():
            emit("linearise (colour JVP + depth differences)", kernels,
                 timed(lambda level=level: level.linearize(delta, steps), args.runs))
            emit("depth residuals at 13 poses", kernels,
                 timed(lambda level=level: level._depth_residuals(torch.stack([delta] * 13)), args.runs))
            emit("gaze search: 24 warped turns", kernels,
                 timed(lambda on=on: turned_fits(at_pose, cam, coarse_target, turns, 4, cfg.min_alpha, on),
                       args.runs))
    local_cfg = load_config("default").local
    filled = torch.from_numpy(fill_invalid(depth, valid_mask(depth)))
    model = build_local_model(rgb, filled, cam, local_cfg, backend="cpu")  # warm-up, and the steps it takes
    emit("local model fit, per step (the default's fit of the frame)", "compiled",
         round(timed(lambda: build_local_model(rgb, filled, cam, local_cfg, backend="cpu"), max(args.runs // 4, 3))
               / model.iters, 3), steps=model.iters)
    n = 4
    poses = se3_exp(0.05 * torch.randn(n + 1, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    meas = poses[1:] @ torch.linalg.inv(poses[:-1])
    w = torch.ones(n, dtype=torch.float64)

    def f(x):
        cur = torch.cat([poses[:1], se3_exp(x.reshape(n, 6)) @ poses[1:]])
        return consistency_loss(cur, meas, w)

    x0 = torch.zeros(6 * n, dtype=torch.float64)
    emit("window consistency gradient + Hessian", "autograd",
         timed(lambda: (torch.autograd.functional.jacobian(f, x0, vectorize=True),
                        torch.autograd.functional.hessian(f, x0, vectorize=True)), args.runs))
    emit("window consistency gradient + Hessian", "closed form",
         timed(lambda: _Consistency(meas, w, 1.0, 1e-3).derivatives(list(poses)), args.runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
