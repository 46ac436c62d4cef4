"""Checkpoint and resume (issue: reliability, section 3): a run killed with SIGKILL and resumed ends with the same
trajectory as an uninterrupted run; the smoother survives pickling; resume errors are one line."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import chain, relative

from rrto_slam.backend.factor_graph import PoseSmoother
from rrto_slam.checkpoint import FORMAT, STATE_CLASSES, checkpoint_path, load_checkpoint
from rrto_slam.cli import main
from rrto_slam.errors import InputError
from rrto_slam.file_interface import read_tum_trajectory
from rrto_slam.state import decode, encode

CLI = [sys.executable, "-m", "rrto_slam.cli"]


def _feed(sm: PoseSmoother, poses, ks, rng) -> list[dict]:
    out = []
    for k in ks:
        d = relative(poses[k - 1], poses[k])
        sm.add_transition(k - 1, k, d, float(rng.uniform(0.2, 1.0)), poses[k])
        window = {i: poses[i] for i in range(max(0, k - 3), k + 1)}
        sm.set_window(max(0, k - 3), window, [0.002] * 3 + [0.004] * 3)
        out.append(sm.solve())
    return out


def _stored(obj):
    """``obj`` through a checkpoint's plain state format and back (``torch.load(weights_only=True)``)."""
    buffer = io.BytesIO()
    torch.save(encode(obj, STATE_CLASSES), buffer)
    buffer.seek(0)
    return decode(torch.load(buffer, weights_only=True), STATE_CLASSES)


def test_a_stored_smoother_continues_exactly():
    poses = chain(14, seed=2)
    rng = np.random.default_rng(0)
    sm = PoseSmoother(lag=4.0)
    sm.add_first(0, poses[0])
    _feed(sm, poses, range(1, 8), rng)
    clone = _stored(sm)
    assert clone.size == sm.size and clone.between_factors == sm.between_factors
    a = _feed(sm, poses, range(8, 14), np.random.default_rng(1))
    b = _feed(clone, poses, range(8, 14), np.random.default_rng(1))
    for ea, eb in zip(a, b):
        assert ea.keys() == eb.keys()
        for k in ea:
            np.testing.assert_array_equal(ea[k], eb[k])


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    from rrto_slam.synthetic import write_sequence

    out = tmp_path_factory.mktemp("ckpt_seq")
    write_sequence(out, frames=7, width=64, height=48, seed=5, motion="smooth")
    return out


def _wait_for_checkpoint(run, proc, at_least: int, timeout: float = 300.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, "the run ended before it could be killed"
        try:
            if load_checkpoint(run)["loop"].next_position >= at_least:
                return
        except InputError:
            pass
        time.sleep(0.2)
    raise AssertionError("no checkpoint appeared in time")


@pytest.mark.parametrize("kind", ["rgbd", "video"])  # sensor depth; monocular geometric depth
def test_sigkill_then_resume_gives_the_uninterrupted_trajectory(small_sequence, tmp_path, kind):
    ref, run = tmp_path / "ref", tmp_path / "run"
    source = small_sequence / "video.mp4" if kind == "video" else small_sequence
    common = ["--no-progress", "--seed", "7", "--checkpoint-every", "1", "--config", "fast"]
    assert main(["track", str(source), "--out", str(ref)] + common) == 0  # in this process: one start-up less
    assert not checkpoint_path(ref).exists()  # a complete run leaves no checkpoint behind

    proc = subprocess.Popen(CLI + ["track", str(source), "--out", str(run)] + common,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for_checkpoint(run, proc, at_least=3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert json.loads((run / "run.json").read_text())["status"] == "running"
    assert not (run / "trajectory.txt").exists()  # nothing that looks like a finished run
    assert load_checkpoint(run)["loop"].next_position >= 3  # a whole checkpoint (a .tmp beside it may be torn)

    assert main(["track", "--resume", str(run), "--no-progress"]) == 0  # another process than the killed one's
    t_ref, p_ref = read_tum_trajectory(ref / "trajectory.txt")
    t_run, p_run = read_tum_trajectory(run / "trajectory.txt")
    np.testing.assert_array_equal(t_ref, t_run)
    assert np.abs(p_ref - p_run).max() <= 1e-5
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "complete" and doc["frames_tracked"] == 7
    assert not checkpoint_path(run).exists()


def test_resume_in_process_keeps_the_random_state(small_sequence, tmp_path):
    """Resuming restores the process-wide torch / NumPy generators along with the tracker."""
    from rrto_slam.checkpoint import LoopState, restore_random_state, save_checkpoint
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import Tracker

    src = open_source(small_sequence)
    cfg = load_config("default", ["mapping.replay_iters=2", "local.max_iters=5"])
    tracker = Tracker(src.intrinsics, cfg, n_frames=len(src))
    tracker.step(src[0])
    torch.manual_seed(11)
    np.random.seed(11)
    save_checkpoint(tmp_path, tracker, LoopState(1, [], 0.0), src)
    expect_t, expect_n = torch.rand(3), np.random.rand(3)
    state = load_checkpoint(tmp_path)
    restore_random_state(state)
    np.testing.assert_array_equal(torch.rand(3).numpy(), expect_t.numpy())
    np.testing.assert_array_equal(np.random.rand(3), expect_n)
    assert state["format"] == FORMAT and set(state["tracker"]) == set(Tracker.STATE_KEYS)  # records and models only
    clone = Tracker.restore(src.intrinsics, state["config"], len(src), state["depth"], state["tracker"])
    assert len(clone.records) == 1 and len(clone.gmap) == len(tracker.gmap)
    assert torch.equal(clone.records[0].pose, tracker.records[0].pose)
    for name in ("means", "quats", "log_scales", "opacity_logits", "colors"):
        assert torch.equal(getattr(clone.gmap.cloud, name), getattr(tracker.gmap.cloud, name))
    # the optimiser still drives the restored parameters (not copies of them) and kept its moments
    restored = {id(p) for g in clone.gmap.opt.param_groups for p in g["params"]}
    assert id(clone.gmap.cloud.colors) in restored
    assert len(clone.gmap.opt.state) == len(tracker.gmap.opt.state) > 0


def test_resume_errors_are_one_line(small_sequence, tmp_path, capfd):
    """Each refusal of ``track --resume`` is one line on stderr (the process's own descriptor: a library's line
    would show) and exit code 2."""
    from rrto_slam.cli import main

    def resume(*extra) -> str:
        assert main(["track", *extra, "--resume", str(tmp_path)]) == 2
        return capfd.readouterr().err

    err = resume()
    assert "not an rrto-slam run folder" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / ".lock").exists()
    (tmp_path / "run.json").write_text(json.dumps({"status": "interrupted"}))
    err = resume()
    assert "no checkpoint.pt to resume from" in err and len(err.strip().splitlines()) == 1
    assert "give --resume alone" in resume(str(small_sequence))
    torch.save({"format": 1, "tracker": None}, tmp_path / "checkpoint.pt")  # the layout before frame records
    err = resume()
    assert "a checkpoint of format 1 (an earlier rrto-slam)" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    assert "not an rrto-slam checkpoint" in resume()
    assert os.path.getsize(tmp_path / "checkpoint.pt") == len(b"not a checkpoint")  # left for the user to inspect
