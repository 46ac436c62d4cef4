#!/usr/bin/env python3
"""How well the tracker's Gauss-Newton model predicts its own cost: along each step, where the cost is lowest.

    python tools/gn_steps.py $DATA/7scenes-redkitchen-dev --stride 5 --resolution 160x120
    python tools/gn_steps.py $DATA/7scenes-redkitchen-dev --set tracking.depth_edge=0

For each of ``--pairs`` transitions (frame k against frame k-1's local model, sensor depth, the preset's
full-resolution level), the pose the tracker converges to is moved off by a fixed small turn and shift, and three
Gauss-Newton steps are taken from there. For each step the full-resolution cost is evaluated at ``t`` times the
step for every ``t`` in ``--multiples``; the multiple with the lowest cost is ``best``, and ``parabola`` is the
minimum of the parabola through 0, 1 and 2 steps. A model whose curvature matches the cost gives about 1; a
Hessian that overstates the curvature gives steps that stop short (``best`` above 1), and a solve that takes more
iterations to converge than it would need. ``depth_kept``: the fraction of the target's measured depth pixels the
depth term compares (``tracking.depth_edge``). One JSON line per pair, then a summary with the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rrto_slam  # noqa: E402,F401,I001  (first: sets the OpenMP wait policy before torch loads libgomp)
import torch  # noqa: E402

from rrto_slam.config import load_config  # noqa: E402
from rrto_slam.data import open_source  # noqa: E402
from rrto_slam.depth import fill_invalid, valid_mask  # noqa: E402
from rrto_slam.geometry import se3_exp  # noqa: E402
from rrto_slam.tracking import build_local_model, track_pose  # noqa: E402
from rrto_slam.optim.lm import step_pixels  # noqa: E402
from rrto_slam.tracking.pose import AlignmentLevel, fd_steps, level_config  # noqa: E402

OFFSET = (0.004, -0.003, 0.002, 0.003, 0.002, -0.004)  # the move off the converged pose: [omega (rad), v (depths)]


def pair(src, k: int, cfg, multiples) -> dict:
    """Frame k against frame k-1's local model: per Gauss-Newton step its length and where the cost is lowest."""
    f0, f1 = src[k - 1], src[k]
    measured = valid_mask(f0.depth)
    local = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(fill_invalid(f0.depth, measured)),
                              src.intrinsics, cfg.local, measured=torch.from_numpy(measured))
    rgb, depth = torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth)
    solved = track_pose(local.cloud, src.intrinsics, rgb, depth, torch.eye(4, dtype=torch.float64), cfg.tracking,
                        median_depth=local.median_depth, depth_splats=local.measured)
    tracking = level_config(cfg.tracking, 1)
    level = AlignmentLevel(local.cloud, src.intrinsics, rgb, depth, 1, tracking, cfg.backend, local.measured)
    steps = fd_steps(tracking, local.median_depth)
    offset = torch.tensor(OFFSET, dtype=torch.float64)
    offset[3:] *= local.median_depth
    x = se3_exp(offset) @ solved.delta
    kept = (round(float((level.target_depth > 0).sum()) / max(int(valid_mask(f1.depth).sum()), 1), 3)
            if level.use_depth else None)  # tracking.lambda_depth 0: colour alone
    out = {"frame": k, "depth_kept": kept, "step_px": [], "best": [], "parabola": []}
    for _ in range(3):
        lin = level.normal_equations(x, steps)
        step = -torch.linalg.solve(lin.hess + tracking.lm_lambda * torch.diag(torch.diag(lin.hess)), lin.grad)
        cost = {t: level.trial(se3_exp(t * step) @ x, lin.aux)[0] for t in sorted({0.0, 1.0, 2.0, *multiples})}
        c0, c1, c2 = cost[0.0], cost[1.0], cost[2.0]
        curvature = c0 - 2 * c1 + c2
        out["step_px"].append(round(step_pixels(step, src.intrinsics.focal, local.median_depth), 4))
        out["best"].append(min(cost, key=cost.get))
        out["parabola"].append(round((3 * c0 - 4 * c1 + c2) / (2 * curvature), 3) if curvature > 0 else None)
        x = se3_exp(step) @ x
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", help="an RGB-D sequence (TUM, 7-Scenes, ...)")
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--resolution", default="160x120", help="WxH")
    ap.add_argument("--pairs", default="1,11,31,51", help="frames k (in strided frames) tracked against k-1")
    ap.add_argument("--multiples", default="0.5,1.5,3,4", help="further multiples of each step to evaluate")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    src = open_source(args.sequence, resolution=(width, height), stride=args.stride)
    if not src.has_depth:
        ap.error(f"{args.sequence}: no depth frames; the depth term needs sensor depth")
    cfg = load_config(args.preset, args.set)
    multiples = [float(v) for v in args.multiples.split(",") if v]
    rows = []
    for k in (int(v) for v in args.pairs.split(",")):
        if not 0 < k < len(src):
            ap.error(f"--pairs: frame {k} is not in 1..{len(src) - 1}")
        rows.append(pair(src, k, cfg, multiples))
        print(json.dumps(rows[-1]), flush=True)
    first = [r["best"][0] for r in rows]
    later = [b for r in rows for b in r["best"][1:]]
    parabola = [p for r in rows for p in r["parabola"] if p is not None]
    print(json.dumps({"summary": True, "depth_edge": cfg.tracking.depth_edge, "pairs": len(rows),
                      "median_depth_kept": statistics.median(r["depth_kept"] for r in rows)
                      if rows[0]["depth_kept"] is not None else None,
                      "median_best_first_step": statistics.median(first),
                      "median_best_later_steps": statistics.median(later),
                      "median_parabola": round(statistics.median(parabola), 3) if parabola else None}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
