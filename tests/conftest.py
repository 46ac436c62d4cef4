"""Shared fixtures. Real data lives in ../shared/data (skipped cleanly when absent); synthetic data comes
from the project's own generator, rendered once per session into a temporary folder."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads libgomp; see rrto_slam/__init__.py

import numpy as np
import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes-redkitchen-dev"
EVO_TRAJECTORIES = SHARED_DATA / "evo-trajectories"


@pytest.fixture
def seven_scenes() -> Path:
    if not (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        pytest.skip(f"7-Scenes dev data not found at {SEVEN_SCENES}")
    return SEVEN_SCENES


@pytest.fixture
def evo_trajectories() -> Path:
    if not (EVO_TRAJECTORIES / "freiburg1_xyz-groundtruth.txt").is_file():
        pytest.skip(f"evo trajectories not found at {EVO_TRAJECTORIES}")
    return EVO_TRAJECTORIES


@pytest.fixture(scope="session")
def synth_smooth(tmp_path_factory) -> Path:
    from rrto_slam.synthetic import write_sequence

    out = tmp_path_factory.mktemp("synth_smooth")
    write_sequence(out, frames=12, width=80, height=60, seed=3, motion="smooth")
    return out


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    """A tiny RGB-D sequence (5 frames at 40x30, with its video) for the bad-input and hostile-input tests; a module
    may define its own ``seq``."""
    from rrto_slam.synthetic import write_sequence

    out = tmp_path_factory.mktemp("tiny_seq")
    write_sequence(out, frames=5, width=40, height=30, seed=1, motion="smooth")
    return out


@pytest.fixture(scope="module")
def done(seq, tmp_path_factory) -> Path:
    """A finished run of ``seq`` (the fast preset, a few iterations)."""
    from rrto_slam.cli import main

    run = tmp_path_factory.mktemp("tiny_done") / "run"
    assert main(["track", str(seq), "--out", str(run), "--config", "fast", "--no-progress", "--set",
                 "local.max_iters=3", "--set", "mapping.replay_iters=1"]) == 0
    return run


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


def chain(n: int, seed: int = 0) -> list[np.ndarray]:
    """n world-to-camera poses of a random walk: ``P_k = Delta_k P_{k-1}`` with small seeded steps."""
    from rrto_slam.geometry import se3_exp

    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = se3_exp(torch.from_numpy(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.05, 3)])).numpy()
        poses.append(step @ poses[-1])
    return poses


def relative(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """The transition ``Delta`` with ``pb = Delta pa`` (world-to-camera poses)."""
    return pb @ np.linalg.inv(pa)


def track_frames(tracker, src, first: int, last: int):
    """``tracker`` stepped through source positions first..last-1; returns it."""
    for p in range(first, last):
        tracker.step(src[p], p)
    return tracker


def through_checkpoint(tracker, src, position: int, folder: Path):
    """``tracker`` (stopped before source ``position``) written to a checkpoint in ``folder`` and restored from it,
    with the process's random state, as ``track --resume`` restores it."""
    from rrto_slam.checkpoint import LoopState, load_checkpoint, restore_random_state, save_checkpoint
    from rrto_slam.pipeline import Tracker

    save_checkpoint(folder, tracker, LoopState(position, [], 0.0), src)
    state = load_checkpoint(folder)
    restore_random_state(state)
    return Tracker.restore(src.intrinsics, state["config"], len(src), state["depth"], state["tracker"])
