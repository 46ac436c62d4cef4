"""A reference with gaps (a motion capture that lost the markers) and benchmark-sized timestamps: every frame is
tracked, each output keeps the timestamps to the digit, and scores say on how many frames they were computed."""

import csv
import json

import numpy as np
import pytest

from rrto_slam.cli import main
from rrto_slam.evaluation import evaluate_frames, transition_errors
from rrto_slam.file_interface import format_timestamp, read_tum_trajectory
from rrto_slam.synthetic import write_sequence
from tests.conftest import chain

T0 = 1305031102.175304  # a TUM RGB-D stamp: .6g would write 1.30503e+09


def _retime(folder, drop: set[int]):
    """Shift every stamp of a TUM-layout folder by T0 and drop the reference poses of frames ``drop``; returns
    the colour stamps as written."""
    stamps = []
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        lines, k = [], 0
        for line in (folder / name).read_text().splitlines():
            if line.startswith("#"):
                lines.append(line)
                continue
            t, rest = line.split(" ", 1)
            text = f"{float(t) + T0:.6f}"
            if name == "rgb.txt":
                stamps.append(text)
            if not (name == "groundtruth.txt" and k in drop):
                lines.append(f"{text} {rest}")
            k += 1
        (folder / name).write_text("\n".join(lines) + "\n")
    return stamps


@pytest.fixture(scope="module")
def gappy(tmp_path_factory):
    out = tmp_path_factory.mktemp("gappy")
    write_sequence(out, frames=6, width=64, height=48, seed=5, video=False)
    return out, _retime(out, drop={3})


def test_track_with_a_gap_in_the_reference(gappy, tmp_path, capsys):
    folder, stamps = gappy
    run = tmp_path / "run"
    assert main(["track", str(folder), "--variant", "rrto", "--config", "fast", "--out", str(run),
                 "--no-progress"]) == 0
    assert "evaluated on 5 of 6 frames" in capsys.readouterr().out
    meta = json.loads((run / "run.json").read_text())
    assert meta["frames_tracked"] == 6 and meta["evaluated_frames"] == 5 and meta["frames"] == 6
    assert meta["ate_rmse"] < 0.01
    # c_k is ranked against the transitions whose two frames have a reference (2->3 and 3->4 have not)
    assert meta["confidence_spearman_trans"] is not None
    with open(run / "frames.csv", newline="") as f:
        assert [r["timestamp"] for r in csv.DictReader(f)] == stamps
    ts, _ = read_tum_trajectory(run / "trajectory.txt")
    assert [format_timestamp(t) for t in ts] == stamps
    # eval of the run folder against its own source, and against the TUM file, on the same 5 frames
    assert main(["eval", str(run)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("evaluated on"))
    assert line.split() == ["evaluated", "on", "5", "of", "6", "frames"]
    assert main(["eval", str(run), "--gt", str(folder / "groundtruth.txt"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["evaluated_frames"], out["frames"]) == (5, 6)
    assert out["ate_rmse"] == pytest.approx(meta["ate_rmse"], abs=2e-6)


def test_compare_scores_the_frames_that_have_a_reference(gappy, tmp_path):
    folder, _ = gappy
    out = tmp_path / "cmp"
    assert main(["compare", str(folder), "--variants", "photometric", "--config", "fast", "--max-frames", "5",
                 "--out", str(out), "--no-progress"]) == 0
    row = json.loads((out / "compare.json").read_text())[0]
    assert (row["evaluated_frames"], row["frames"]) == (4, 5) and row["ate_rmse"] < 0.01
    assert "Evaluated on 4 of 5 frames" in (out / "compare.md").read_text()


def test_compare_refuses_only_when_fewer_than_three_frames_have_a_reference(tmp_path, capsys):
    folder = tmp_path / "sparse"
    write_sequence(folder, frames=4, width=64, height=48, seed=5, video=False)
    _retime(folder, drop={1, 2})
    code = main(["compare", str(folder), "--variants", "photometric", "--config", "fast", "--out",
                 str(tmp_path / "cmp"), "--no-progress"])
    assert code == 2
    assert "only 2 of 4 frames have a reference pose; at least 3 are needed" in capsys.readouterr().err
    assert not (tmp_path / "cmp").exists()


def test_transition_errors_skip_transitions_into_and_out_of_a_gap():
    poses = chain(5, seed=2)  # world-to-camera
    c2w = [np.linalg.inv(p) for p in poses]
    deltas = [None] + [poses[k] @ np.linalg.inv(poses[k - 1]) for k in range(1, 5)]
    ref = list(c2w)
    ref[2] = None
    t_err, r_err = transition_errors(deltas, ref)
    assert np.isnan(t_err[[1, 2]]).all() and np.isnan(r_err[[1, 2]]).all()  # 1->2 and 2->3
    assert np.allclose(t_err[[0, 3]], 0, atol=1e-9) and np.allclose(r_err[[0, 3]], 0, atol=1e-6)
    m = evaluate_frames(np.stack(c2w), ref)
    assert (m["evaluated_frames"], m["frames"], m["pairs"]) == (4, 5, 4) and m["ate_rmse"] < 1e-9
    assert evaluate_frames(np.stack(c2w), [c2w[0], None, None, None, c2w[4]]) == {"evaluated_frames": 2,
                                                                                  "frames": 5}


@pytest.mark.parametrize("ts", [T0, 0.1, 1 / 30, 1403636579763555584e-9, 0.0, 12345.5])
def test_format_timestamp_reads_back_exactly(ts):
    text = format_timestamp(ts)
    assert float(text) == ts
    assert "e" not in text.lower() or ts == 0
