#!/usr/bin/env python3
"""Tracking benchmark: runs `rrto-slam track` once per preset (and variant) on one input, one JSON line each.

Keys: preset, variant, frames_tracked, ate_rmse (Sim(3)-aligned, metres), rpe_trans_rmse, rpe_rot_rmse_deg (run.json's
names, which are eval's), seconds_per_frame, peak_rss_mb, stage_seconds (per stage), plus `speedup_vs_first` (first
preset's seconds per frame / this one's, within the same round of `--repeat`). Runs are sequential, so the ratios
come from one machine in one session.
The previous default is kept as a preset (configs/default-v1.yaml), so the speed-up of the current one is measured
against it on the same frames in one invocation:

    python tools/bench_tracking.py $DATA/7scenes-redkitchen-dev --presets default-v1,default \\
        --stride 5 --resolution 160x120
    python tools/bench_tracking.py $DATA/7scenes-redkitchen-dev --presets paper-tanks,default \\
        --stride 5 --resolution 160x120
    python tools/bench_tracking.py $DATA/7scenes-redkitchen-dev --variants photometric,rrto-graph \\
        --stride 5 --resolution 160x120

A preset written `PRESET@REV` runs that preset on the code of git revision REV instead of this tree's (checked out
in a temporary `git worktree` of this repository, imported through PYTHONPATH, a two-frame run first to compile its
kernels, removed afterwards): the default
users ran before the speed work, its code and its settings, beside today's on the same frames in one invocation
(`default-v1` keeps only the settings, so every change of the code shared by both speeds it up too):

    python tools/bench_tracking.py $DATA/7scenes-redkitchen-dev --presets default@8ceda66,default \\
        --stride 5 --resolution 160x120

Figures of such a run come from its own run.json (older versions name ATE and RPE_t `ate_rmse_sim3_m` and
`rpe_trans_rmse_m`: the same Sim(3)-aligned RMSE).

This machine's speed drifts by more than a tenth between two runs of the same code minutes apart. `--repeat N` runs
the whole list N times, alternating (default-v1, default, default-v1, default, ...), and then prints one summary line
per preset: `"summary": true`, the median and the least of its seconds per frame, and `speedup_vs_first` as the
median over the rounds of the ratio within each round (first preset's seconds per frame / this one's in the same
round), with `speedup_per_round`: the ratio of two runs a few minutes apart rather than of two medians.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from contextlib import ExitStack, contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# what older versions' run.json called the figures printed here
OLD_KEYS = {"ate_rmse": "ate_rmse_sim3_m", "rpe_trans_rmse": "rpe_trans_rmse_m"}


@contextmanager
def checkout(rev: str):
    """A temporary `git worktree` of this repository at ``rev`` (detached), removed on exit."""
    tmp = Path(tempfile.mkdtemp(prefix="rrto-bench-code-"))
    tree = tmp / rev.replace("/", "_")
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tree), rev],
                       check=True, stdout=subprocess.DEVNULL)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"bench_tracking.py: cannot check out {rev!r} of {ROOT} (a git clone with its history "
                         f"is needed for PRESET@REV): {exc}") from None
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("--presets", default="default")
    ap.add_argument("--variants", default=None, help="comma-separated variants (default: each preset's own)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--resolution", default=None)
    ap.add_argument("--out", default=None, help="keep the run folders here (default: a temporary folder)")
    ap.add_argument("--set", action="append", default=[], help="extra overrides for every preset")
    ap.add_argument("--repeat", type=int, default=1, help="run the list this many times, alternating, then summarise")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    root = Path(args.out or tempfile.mkdtemp(prefix="rrto-bench-"))
    variants = args.variants.split(",") if args.variants else [None]
    plan, names = [], []
    runs = [(p, v) for p in args.presets.split(",") for v in variants]
    for preset, variant in runs * args.repeat:
        name = Path(preset).stem  # a preset name, or a YAML file's name
        names.append(name if variant is None else f"{name}-{variant}")
        repeat = names.count(names[-1])  # a preset named twice runs twice (the machine's noise), in folders of its own
        plan.append((preset, variant, root / (names[-1] if repeat == 1 else f"{names[-1]}-{repeat}")))
    taken = [str(run) for _, _, run in plan if run.is_dir() and any(run.iterdir())]
    if taken:  # track refuses to overwrite a run; say so before the first preset has run for minutes
        print(f"bench_tracking.py: {', '.join(taken)} already hold a run: pick another --out", file=sys.stderr)
        return 2
    results = []  # seconds per frame of each run, in the order run
    with ExitStack() as stack:
        first_of = {p.split("@", 1)[1]: (p, v) for p, v in reversed(runs) if "@" in p}  # REV -> its first entry
        trees = {rev: stack.enter_context(checkout(rev)) for rev in first_of}
        # a first short run on each checked-out code compiles its kernels (this tree's are cached by its own runs)
        warm_root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rrto-bench-warm-")))
        for rev, (preset, variant) in first_of.items():
            _run(argparse.Namespace(**{**vars(args), "max_frames": 2}), preset, variant, warm_root / rev, trees)
        for i, (preset, variant, run) in enumerate(plan):
            meta = _run(args, preset, variant, run, trees)
            spf = meta["seconds_per_frame"]
            if i % len(runs) == 0:  # each round's first run is what its speed-ups are against
                first_spf = spf
            keys = ("frames_tracked", "ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "seconds_per_frame",
                    "peak_rss_mb", "stage_seconds", "confidence_spearman_trans", "transitions")
            figures = {k: meta.get(k, meta.get(OLD_KEYS.get(k, k))) for k in keys}
            print(json.dumps({"preset": preset, "variant": meta["variant"], "run": str(run), **figures,
                              "speedup_vs_first": round(first_spf / spf, 2)}), flush=True)
            results.append(spf)
    if args.repeat > 1:
        for line in summarise(names[:len(runs)], results, len(runs)):
            print(json.dumps(line), flush=True)
    return 0


def _run(args, preset: str, variant: str | None, run: Path, trees: dict[str, Path]) -> dict:
    """One `track` run of ``preset`` (``PRESET@REV``: on the code checked out in ``trees[REV]``); its run.json."""
    env, cwd, source = None, None, args.input
    if "@" in preset:  # run from the checkout (``-m`` puts the working folder first on the path), paths absolute
        preset, rev = preset.split("@", 1)
        cwd = trees[rev]
        path = [str(cwd)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
        source = str(Path(source).resolve()) if Path(source).exists() else source
        preset = str(Path(preset).resolve()) if Path(preset).is_file() else preset
    cmd = [sys.executable, "-m", "rrto_slam.cli", "track", source, "--out", str(run.resolve()), "--config", preset,
           "--stride", str(args.stride), "--no-progress"]
    if variant:
        cmd += ["--variant", variant]
    if args.max_frames:
        cmd += ["--max-frames", str(args.max_frames)]
    if args.resolution:
        cmd += ["--resolution", args.resolution]
    for item in args.set:
        cmd += ["--set", item]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env, cwd=cwd)
    return json.loads((run / "run.json").read_text())


def summarise(names: list[str], seconds: list[float], per_round: int) -> list[dict]:
    """One summary per entry of a round (``names``) from the seconds per frame of every run, round after round."""
    rounds = [seconds[i:i + per_round] for i in range(0, len(seconds), per_round)]
    out = []
    for j, name in enumerate(names):
        mine = [r[j] for r in rounds]
        ratios = [r[0] / r[j] for r in rounds]
        out.append({"summary": True, "preset": name, "runs": len(mine),
                    "seconds_per_frame_median": round(statistics.median(mine), 4),
                    "seconds_per_frame_min": round(min(mine), 4),
                    "speedup_vs_first": round(statistics.median(ratios), 2),
                    "speedup_per_round": [round(x, 2) for x in ratios]})
    return out


if __name__ == "__main__":
    raise SystemExit(main())
