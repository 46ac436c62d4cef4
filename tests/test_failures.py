"""Numerical failures do not end a run: injected NaN solves, a noise frame, a black frame, a duplicated frame."""

import json

import cv2
import numpy as np
import pytest
import torch

from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.pipeline import read_frames_csv, track_sequence
from rrto_slam.synthetic import write_sequence
from rrto_slam.tracking import TrackResult, track_pose


def _nan_on(calls_to_break) -> dict:
    """A forward solver (Tracker's seam) whose solves number 1, 2, ... listed return NaN; the backward solves keep
    the real one. Returns the tracker options for :func:`track_sequence`."""
    state = {"forward": 0}

    def forward(*args, **kwargs):
        res = track_pose(*args, **kwargs)
        state["forward"] += 1
        if state["forward"] in calls_to_break:
            return TrackResult(torch.full((4, 4), float("nan"), dtype=torch.float64), float("nan"), res.iters, False)
        return res

    return {"forward_solver": forward}


def test_a_nan_solve_is_retried(synth_smooth):
    failing = _nan_on({2})  # frame 2's first solve breaks, its retry (solve 3) does not
    res = track_sequence(open_source(synth_smooth, max_frames=5), load_config("fast"), None, progress=False,
                         **failing)
    assert res.summary["status"] == "complete"
    assert [r.get("retried") for r in res.rows[1:]] == [False, True, False, False]
    assert not any(r.get("failed") for r in res.rows[1:])
    assert res.summary["transitions"]["retries"] == 1 and res.summary["transitions"]["failures"] == 0
    assert res.summary["ate_percent_of_path"] < 5


def test_a_transition_that_keeps_failing_is_marked_unreliable(synth_smooth, tmp_path):
    failing = _nan_on({2, 3})  # frame 2: the solve and its retry break
    res = track_sequence(open_source(synth_smooth, max_frames=5), load_config("fast"), tmp_path, progress=False,
                         **failing)
    assert res.summary["status"] == "complete" and res.summary["frames_tracked"] == 5
    row = res.rows[2]
    assert row["failed"] and row["c"] == 0.0 and row["factor"] == "weak"
    assert res.rows[3]["gate"] == "fallback"  # nothing is warm-started from a failed transition
    counts = json.loads((tmp_path / "run.json").read_text())["transitions"]
    assert counts["failures"] == 1 and counts["retries"] == 1 and counts["weak_factors"] >= 1
    csv_rows = read_frames_csv(tmp_path / "frames.csv")
    assert csv_rows[2]["failed"] == "True" and csv_rows[2]["retried"] == "True"
    assert np.isfinite(res.poses_c2w).all()


@pytest.fixture(scope="module")
def faulty_sequence(tmp_path_factory):
    """Frames 0-9 of a smooth sequence; frame 3 pure noise, frame 5 black, frame 7 a copy of frame 6."""
    out = tmp_path_factory.mktemp("faulty")
    write_sequence(out, frames=10, width=80, height=60, seed=5, video=False)
    names = sorted((out / "rgb").iterdir())
    rng = np.random.default_rng(0)
    cv2.imwrite(str(names[3]), rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    cv2.imwrite(str(names[5]), np.zeros((60, 80, 3), np.uint8))
    cv2.imwrite(str(names[7]), cv2.imread(str(names[6])))
    return out


def test_faulty_frames_do_not_end_the_run(faulty_sequence, tmp_path):
    """With sensor depth the depth term carries the broken colour frames: the run completes on track."""
    res = track_sequence(open_source(faulty_sequence), load_config("fast"), tmp_path, progress=False)
    s = res.summary
    assert s["status"] == "complete" and s["frames_tracked"] == 10
    assert np.isfinite(res.poses_c2w).all() and s["ate_percent_of_path"] < 5, s
    rows = read_frames_csv(tmp_path / "frames.csv")  # frames.csv marks what happened to every transition
    assert len(rows) == 10 and all(r["c"] != "" and r["failed"] in ("True", "False") for r in rows[1:])


def test_colour_only_tracking_flags_the_noise_frame(faulty_sequence):
    """Without the depth term nothing can track a frame of noise: its transitions are flagged, the run goes on."""
    cfg = load_config("fast", ["tracking.lambda_depth=0"])
    res = track_sequence(open_source(faulty_sequence), cfg, None, progress=False)
    assert res.summary["status"] == "complete" and np.isfinite(res.poses_c2w).all()
    for k in (3, 4):  # into and out of the noise frame
        assert res.rows[k]["failed"] or res.rows[k]["c"] < cfg.reliability.tau_c, (k, res.rows[k])
    assert res.rows[2]["c"] > res.rows[3]["c"] or res.rows[3]["failed"]


def test_depth_of_another_size_names_the_file_and_frame(tmp_path, capsys):
    """Found from the file headers before the run starts (nothing is written), naming the depth file."""
    data = tmp_path / "seq"
    write_sequence(data, frames=3, width=80, height=60, seed=1, video=False)
    bad = sorted((data / "depth").iterdir())[1]
    cv2.imwrite(str(bad), cv2.resize(cv2.imread(str(bad), cv2.IMREAD_UNCHANGED), (40, 30),
                                     interpolation=cv2.INTER_NEAREST))
    from rrto_slam.cli import main

    out = tmp_path / "run"
    code = main(["track", str(data), "--out", str(out), "--config", "fast", "--no-progress"])
    assert code == 2
    assert f"{bad}: depth is 40x30 but colour is 80x60" in capsys.readouterr().err
    assert not out.exists()
