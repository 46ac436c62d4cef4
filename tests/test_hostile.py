"""A hostile or careless user: run folders someone hands you, planted links and checkpoints, edited run files, and
bad values. Each case ends as a user expects: nothing in a run folder runs code, no link is followed where the tool
creates a file, no user file is replaced, and bad input is one line with exit 2 and nothing half-written.

Tiny data (5 frames at 40x30); every case but the few that track runs in the process, before any frame is tracked.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rrto_slam.cli import main
from rrto_slam.errors import DiskFullError, InputError
from rrto_slam.run_folder import RunFolder

FAST = ["--config", "fast", "--no-progress", "--set", "local.max_iters=3", "--set", "mapping.replay_iters=1"]


def _one_error(capsys, rc: int, expect_rc: int = 2) -> str:
    """The one line a refused command printed (no traceback, nothing else on stderr but log lines)."""
    err = capsys.readouterr().err
    assert rc == expect_rc, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("rrto-slam: error:")]
    assert len(lines) == 1, err
    return lines[0]


class _Payload:
    """A pickle that, loaded with pickle's full powers, creates ``marker``: what a planted checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant_checkpoint(folder: Path, marker: Path, **keys) -> None:
    from rrto_slam import __version__
    from rrto_slam.checkpoint import FORMAT

    torch.save({"format": FORMAT, "version": __version__, **keys, "tracker": _Payload(marker)},
               folder / "checkpoint.pt")


@pytest.fixture
def run(done, tmp_path) -> Path:
    """A copy of the finished run that the test damages."""
    out = tmp_path / "run"
    shutil.copytree(done, out)
    return out


def _edit_meta(run: Path, edit) -> None:
    meta = json.loads((run / "run.json").read_text())
    edit(meta)
    (run / "run.json").write_text(json.dumps(meta))


# -- security: no code from a run folder -------------------------------------------------------------------------------

def test_a_planted_checkpoint_runs_no_code_on_track_resume(run, tmp_path, capsys):
    marker = tmp_path / "PWNED"
    _edit_meta(run, lambda m: m.update(status="interrupted"))
    _plant_checkpoint(run, marker)
    line = _one_error(capsys, main(["track", "--resume", str(run)]))
    assert "not an rrto-slam checkpoint" in line and "nothing in it was run" in line
    assert not marker.exists()
    assert RunFolder(run).holder() is None


def test_a_planted_refine_checkpoint_runs_no_code(run, tmp_path, capsys):
    marker = tmp_path / "PWNED"
    refined = tmp_path / "refined"
    refined.mkdir()
    (refined / "run.json").write_text(json.dumps({"status": "interrupted"}))
    torch.save({"kind": "refine", "format": 2, "state": _Payload(marker)}, refined / "checkpoint.pt")
    line = _one_error(capsys, main(["refine", "--resume", str(refined)]))
    assert "not an rrto-slam checkpoint" in line
    assert not marker.exists()


def test_eval_export_and_view_read_no_checkpoint(run, tmp_path, capsys):
    """A complete run with a planted checkpoint beside it: eval and export never open it."""
    marker = tmp_path / "PWNED"
    _plant_checkpoint(run, marker)
    assert main(["eval", str(run), "--json"]) == 0
    assert main(["export", str(run), "--format", "colmap", "--out", str(tmp_path / "colmap")]) == 0
    from rrto_slam.viewer import load_run_scene

    assert len(load_run_scene(run).poses_c2w) == 5
    assert not marker.exists()


def test_a_sweep_resuming_a_planted_checkpoint_fails_its_row_and_runs_no_code(seq, tmp_path):
    from rrto_slam.sweep import RunSpec, Sequence, execute

    marker = tmp_path / "PWNED"
    spec = RunSpec(Sequence("s", str(seq), {"set": ["local.max_iters=3", "mapping.replay_iters=1"]}), "photometric",
                   None, "fast")
    run_dir = tmp_path / "out" / "s" / "photometric"
    run_dir.parent.mkdir(parents=True)
    assert execute(spec, str(run_dir))["status"] == "complete"
    _edit_meta(run_dir, lambda m: m.update(status="interrupted"))
    _plant_checkpoint(run_dir, marker)
    record = execute(spec, str(run_dir))
    assert record["action"] == "resumed" and record["status"] == "failed"
    assert "not an rrto-slam checkpoint" in record["reason"] and "\n" not in record["reason"]
    assert not marker.exists()


def test_a_checkpoint_of_the_right_keys_but_foreign_objects_is_refused(run, capsys):
    """Plain data that names a class no checkpoint holds is refused while decoding, in one line."""
    from rrto_slam import __version__
    from rrto_slam.checkpoint import FORMAT

    _edit_meta(run, lambda m: m.update(status="interrupted"))
    keys = dict.fromkeys(("source", "loop", "config", "depth", "torch_rng", "numpy_rng"), None)
    torch.save({"format": FORMAT, "version": __version__, **keys, "tracker": {"__type__": "os.system", "id": 0,
                                                                          "state": {}}}, run / "checkpoint.pt")
    line = _one_error(capsys, main(["track", "--resume", str(run)]))
    assert "a damaged or foreign checkpoint" in line and "os.system" in line


# -- security: files the tool creates are created, not followed --------------------------------------------------------

def test_a_lock_that_is_a_link_is_refused_and_its_target_untouched(run, seq, tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (run / ".lock").unlink(missing_ok=True)  # the finished run's own
    os.symlink(victim, run / ".lock")
    line = _one_error(capsys, main(["track", str(seq), "--out", str(run), "--overwrite", *FAST]))
    assert ".lock is a symbolic link" in line
    _edit_meta(run, lambda m: m.update(status="interrupted"))
    line = _one_error(capsys, main(["track", "--resume", str(run)]))
    assert ".lock is a symbolic link" in line
    assert victim.read_text() == "precious\n"


def test_a_lock_that_is_a_hard_link_is_refused(run, tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (run / ".lock").unlink(missing_ok=True)
    os.link(victim, run / ".lock")
    with pytest.raises(InputError, match="not a plain file of its own"):
        RunFolder(run).claim_existing()
    assert victim.read_text() == "precious\n"


def test_a_planted_temporary_file_link_is_never_written_through(tmp_path):
    from rrto_slam.file_interface import atomic_write

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    folder = tmp_path / "run"
    folder.mkdir()
    for name in ("frames.csv.tmp", ".frames.csv.tmp"):  # the old fixed name, and the new names' shape
        os.symlink(victim, folder / name)
    with atomic_write(folder / "frames.csv") as f:
        f.write("index\n0\n")
    assert (folder / "frames.csv").read_text() == "index\n0\n" and victim.read_text() == "precious\n"
    os.symlink(victim, folder / "trajectory.txt")  # a link at the target itself is replaced, not written through
    with atomic_write(folder / "trajectory.txt") as f:
        f.write("0 0 0 0 0 0 0 1\n")
    assert not (folder / "trajectory.txt").is_symlink() and victim.read_text() == "precious\n"
    assert sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp")) == [".frames.csv.tmp",
                                                                                   "frames.csv.tmp"]


# -- data loss: one rule for every command's output --------------------------------------------------------------------

def test_synth_never_writes_into_a_folder_of_other_files(done, tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "rgb.txt").write_text("my own list\n")
    line = _one_error(capsys, main(["synth", "--out", str(user), "--frames", "2", "--width", "16", "--height", "16",
                                    "--overwrite"]))
    assert "not a sequence synth wrote" in line and (user / "rgb.txt").read_text() == "my own list\n"
    before = sorted(p.name for p in done.iterdir())
    line = _one_error(capsys, main(["synth", "--out", str(done), "--frames", "2", "--width", "16", "--height", "16"]))
    assert sorted(p.name for p in done.iterdir()) == before


def test_synth_replaces_its_own_sequence_only_with_overwrite(tmp_path, capsys):
    out = tmp_path / "s"
    argv = ["synth", "--out", str(out), "--frames", "2", "--width", "16", "--height", "16", "--no-video"]
    assert main([*argv, "--seed", "1"]) == 0
    first = (out / "rgb" / "000000.png").read_bytes()
    line = _one_error(capsys, main([*argv, "--seed", "2"]))
    assert "pass --overwrite" in line and (out / "rgb" / "000000.png").read_bytes() == first
    assert main([*argv, "--seed", "2", "--frames", "3", "--overwrite"]) == 0
    assert (out / "rgb" / "000000.png").read_bytes() != first and (out / "rgb" / "000002.png").is_file()
    (out / "notes.txt").write_text("mine\n")
    line = _one_error(capsys, main([*argv, "--overwrite"]))
    assert "files synth did not write (notes.txt)" in line and (out / "notes.txt").is_file()


# -- edited run folders: one line, nothing half-written ----------------------------------------------------------------

@pytest.mark.parametrize("csv_text, expect", [
    ("index,timestamp\n0,0\n1,0.03\n2,0.07\n3,0.1\n999,0.13\n", "frame 999 is not a frame of the run's input"),
    ("index,timestamp\n0,0\n1,0.03\n2,0.07\n3,0.1\n../../etc,0.13\n", "'index' must be a frame number"),
    ("index,timestamp\n", "lists 0 frames, trajectory.txt holds 5 poses"),
])
def test_export_of_an_edited_frame_list_is_refused_whole(run, tmp_path, capsys, csv_text, expect):
    (run / "frames.csv").write_text(csv_text)
    for fmt in ("colmap", "nerfstudio"):
        out = tmp_path / fmt
        line = _one_error(capsys, main(["export", str(run), "--format", fmt, "--out", str(out)]))
        assert expect in line
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("edit, expect", [
    (lambda m: m["source"]["options"].update(evil=1), "'source.options.evil'"),
    (lambda m: m.pop("source"), "no 'source'"),
    (lambda m: m["source"].update(intrinsics=[50.0, 50.0]), "'source.intrinsics' must be [fx, fy, cx, cy]"),
    (lambda m: m["source"].update(resolution="64x48"), "'source.resolution' must be [width, height]"),
    (lambda m: m["source"].update(stride="2"), "'source.stride'"),
    (lambda m: m.update(status=["complete"]), "'status' must be one of"),
    (lambda m: m.update(config=None), "'config' must be a mapping"),
])
def test_a_malformed_run_json_is_one_line_for_every_reader(run, tmp_path, capsys, edit, expect):
    _edit_meta(run, edit)
    for argv in (["export", str(run), "--format", "colmap", "--out", str(tmp_path / "c")],
                 ["export", str(run), "--format", "tum", "--out", str(tmp_path / "t.txt")],
                 ["eval", str(run)], ["refine", str(run), "--iters", "1"]):
        assert expect in _one_error(capsys, main(argv)), argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_run_killed_before_its_first_checkpoint_says_so(run, capsys):
    _edit_meta(run, lambda m: m.update(status="running"))
    line = _one_error(capsys, main(["track", "--resume", str(run)]))
    assert "killed before its first checkpoint" in line and "--overwrite" in line
    for argv in (["eval", str(run)], ["export", str(run), "--format", "tum", "--out", str(run.parent / "t.txt")],
                 ["refine", str(run)]):
        line = _one_error(capsys, main(argv))
        assert "killed before its first checkpoint" in line and "--resume" not in line, argv


def test_resume_of_a_folder_that_is_not_a_run_leaves_nothing_in_it(tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("mine\n")
    line = _one_error(capsys, main(["track", "--resume", str(user)]))
    assert "not an rrto-slam run folder" in line
    assert sorted(p.name for p in user.iterdir()) == ["notes.txt"]


def test_resume_with_other_options_is_refused(run, capsys):
    _edit_meta(run, lambda m: m.update(status="interrupted"))
    line = _one_error(capsys, main(["track", "--resume", str(run), "--config", "default", "--stride", "2"]))
    assert "give --resume alone (got --config)" in line


# -- bad values: one line, exit 2 --------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra, expect", [
    (["--seed", "4294967296"], "seed: 4294967296 is out of range"),
    (["--seed", "99999999999999999999999"], "is out of range"),
    (["--set", "tracking.lambda_depth=inf"], "tracking.lambda_depth: inf is out of range"),
    (["--set", "tracking.lambda_depth=-.inf"], "out of range"),
    (["--intrinsics", "1e-30,1e-30,19.5,14.5"], "field of view"),
    (["--intrinsics", "1e30,1e30,19.5,14.5"], "field of view"),
    (["--resolution", "0x0"], "got '0x0'"),
    (["--view", "--view-port", "70000"], "--port 70000: a port is a number from 0 to 65535"),
])
def test_bad_track_values_are_one_line(seq, tmp_path, capsys, extra, expect):
    out = tmp_path / "r"
    line = _one_error(capsys, main(["track", str(seq), "--out", str(out), "--no-progress", *extra]))
    assert expect in line
    assert not out.exists()


def test_an_intrinsics_file_that_is_a_folder_is_one_line(seq, tmp_path, capsys):
    line = _one_error(capsys, main(["track", str(seq), "--out", str(tmp_path / "r"), "--intrinsics-file",
                                    str(seq)]))
    assert "a folder; the intrinsics file is a text file" in line


@pytest.mark.parametrize("port", ["70000", "-1"])
def test_view_port_out_of_range_is_one_line(done, capsys, port):
    assert f"--port {port}: a port is a number" in _one_error(capsys, main(["view", str(done), "--port", port]))


def test_eval_t_offset_nan_names_the_nan(done, seq, capsys):
    line = _one_error(capsys, main(["eval", str(done), "--gt", str(seq / "groundtruth.txt"), "--t-offset", "nan"]))
    assert "--t-offset nan: the offset must be a finite number" in line


def test_a_yaml_syntax_error_is_one_line(seq, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking: {iters: [1,\n")
    line = _one_error(capsys, main(["track", str(seq), "--out", str(tmp_path / "r"), "--config", str(bad)]))
    assert "not valid YAML (line" in line


# -- TUM lists: sorted, duplicates refused, missing depth named --------------------------------------------------------

def _tum_copy(seq: Path, dest: Path, rgb_lines=None, depth_lines=None) -> Path:
    shutil.copytree(seq, dest)
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines)):
        if lines is not None:
            rows = [ln for ln in (dest / name).read_text().splitlines() if not ln.startswith("#")]
            (dest / name).write_text("\n".join(lines(rows)) + "\n")
    return dest


def test_an_unsorted_rgb_list_is_read_in_time_order(seq, tmp_path):
    from rrto_slam.data import open_source

    shuffled = _tum_copy(seq, tmp_path / "s", rgb_lines=lambda rows: [rows[3], rows[0], rows[4], rows[2], rows[1]])
    src, ref = open_source(shuffled, max_frames=3), open_source(seq, max_frames=3)
    assert np.array_equal(src.timestamps, ref.timestamps)
    assert all(np.array_equal(src[k].rgb, ref[k].rgb) for k in range(3))


def test_a_duplicate_timestamp_is_refused_with_its_lines(seq, tmp_path, capsys):
    dup = _tum_copy(seq, tmp_path / "s", rgb_lines=lambda rows: [*rows[:3], rows[2].split()[0] + " rgb/000004.png"])
    line = _one_error(capsys, main(["track", str(dup), "--out", str(tmp_path / "r")]))
    assert "rgb.txt:3 and line 4: timestamp" in line and "listed twice" in line  # (line 1 was a comment)


def test_a_frame_without_a_depth_entry_is_named_as_such(seq, tmp_path, caplog):
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import Tracker

    sparse = _tum_copy(seq, tmp_path / "s", depth_lines=lambda rows: rows[:2])
    src = open_source(sparse)
    tracker = Tracker(src.intrinsics, load_config("fast", ["local.max_iters=3", "mapping.replay_iters=1"]),
                      n_frames=len(src))
    assert tracker._sensor_depth(src[4]) is None
    assert "no depth frame is associated with the frame" in caplog.text and "no valid pixel" not in caplog.text


# -- the rest of the checklist -----------------------------------------------------------------------------------------

def test_info_counts_what_track_finds_in_a_video_with_a_corrupt_tail(seq, tmp_path, capsys):
    video = tmp_path / "v.mp4"
    data = bytearray((seq / "video.mp4").read_bytes())
    start, end = data.find(b"mdat"), data.find(b"moov")  # the frames' data, then the index (header) at the end
    cut = start + (end - start) // 2
    data[cut:end - 8] = b"\xff" * (end - 8 - cut)  # the second half of the frames' data destroyed, the index kept
    video.write_bytes(bytes(data))
    cap = cv2.VideoCapture(str(video))
    if int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) != 5:
        pytest.skip("this OpenCV build reads no frame count from the damaged file's header")
    info = _one_error(capsys, main(["info", str(video)]))
    track = _one_error(capsys, main(["track", str(video), "--out", str(tmp_path / "r")]))
    assert "does not decode" in info and info == track


def test_a_sweep_naming_a_missing_input_is_refused_before_ray_starts(seq, tmp_path, monkeypatch, capsys):
    import rrto_slam.sweep as sweep

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray was started")

    monkeypatch.setattr(sweep, "_connect", no_ray)
    suite = tmp_path / "suite.yaml"
    suite.write_text(f"sequences: [{seq}, {tmp_path / 'nope'}]\nvariants: [photometric]\n")
    line = _one_error(capsys, main(["sweep", str(suite), "--out", str(tmp_path / "out")]))
    assert "nope: no such input file or folder" in line and not (tmp_path / "out").exists()


def test_a_baseline_that_fails_is_a_row_that_says_why(seq, tmp_path, monkeypatch):
    import rrto_slam.colmap_baseline as colmap_baseline
    from rrto_slam.colmap_baseline import ColmapResult
    from rrto_slam.compare import compare
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source

    src = open_source(seq)
    nothing = ColmapResult([None] * len(src), 0.1, (40, 30), True)
    monkeypatch.setattr(colmap_baseline, "run_colmap", lambda source, folder, width: nothing)
    cfg = load_config("fast", ["local.max_iters=3", "mapping.replay_iters=1"], variant="photometric")
    rows = compare(src, {"photometric": cfg}, tmp_path / "cmp", progress=False, with_colmap=True)
    colmap = rows[-1]
    assert colmap["variant"] == "colmap" and colmap["ate_rmse"] is None
    assert "0 of 5 frames have a pose to score" in colmap["failed"]
    assert rows[0]["ate_rmse"] is not None
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "No scores for colmap: 0 of 5 frames" in md

    def broken(source, folder, width):
        raise RuntimeError("Failed to create any sparse model")

    monkeypatch.setattr(colmap_baseline, "run_colmap", broken)
    rows = compare(src, {"photometric": cfg}, tmp_path / "cmp", progress=False, with_colmap=True, overwrite=True)
    assert rows[-1]["failed"] == "Failed to create any sparse model"


def _small_disk(path: Path, size: str) -> None:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True).returncode:
        pytest.skip("needs root to mount a small tmpfs")


def test_a_full_disk_while_writing_a_checkpoint_names_the_disk(seq, tmp_path, capsys):
    from rrto_slam.state import save_state

    full = tmp_path / "full"
    _small_disk(full, "24k")
    try:
        with pytest.raises(DiskFullError, match=f"no space left on {full} while writing .*checkpoint.pt"):
            save_state(full / "checkpoint.pt", {"big": torch.zeros(100_000)})
        assert list(full.iterdir()) == []
        # a run whose first checkpoint does not fit: exit 1, the disk named, the frames tracked so far kept
        rc = main(["track", str(seq), "--out", str(full / "run"), *FAST, "--checkpoint-every", "2"])
        line = _one_error(capsys, rc, expect_rc=1)
        assert f"no space left on {full} while writing" in line and "tracking stopped after 2 of 5 frames" in line
        poses = [ln for ln in (full / "run" / "trajectory.txt").read_text().splitlines() if not ln.startswith("#")]
        assert "enforce fail" not in line and len(poses) == 2
    finally:
        subprocess.run(["umount", str(full)], check=True)


def test_a_state_round_trip_keeps_types_and_shared_objects():
    from rrto_slam.checkpoint import STATE_CLASSES, LoopState
    from rrto_slam.state import decode, encode

    arr = np.arange(6, dtype=np.uint16).reshape(2, 3)
    t = torch.ones(3, requires_grad=True)
    loop = LoopState(3, [1, 2], 0.5)
    obj = {"a": arr, "b": [arr, np.float64(0.1), np.int64(7), np.bool_(True)], "t": t, "opt": {t: 1}, "l": loop,
           "again": loop, "rng": np.random.default_rng(4), "gen": torch.Generator().manual_seed(3), "s": {3, 1}}
    buffer = io.BytesIO()
    torch.save(encode(obj, STATE_CLASSES), buffer)
    buffer.seek(0)
    back = decode(torch.load(buffer, weights_only=True), STATE_CLASSES)
    assert back["a"].dtype == np.uint16 and np.array_equal(back["a"], arr) and back["b"][0] is back["a"]
    assert type(back["b"][1]) is np.float64 and type(back["b"][2]) is np.int64 and type(back["b"][3]) is np.bool_
    assert back["l"] is back["again"] and back["l"] == loop and back["s"] == {1, 3}
    assert list(back["opt"]) == [back["t"]] and back["t"].requires_grad
    assert back["rng"].random() == np.random.default_rng(4).random()
    assert torch.equal(torch.rand(2, generator=back["gen"]), torch.rand(2, generator=torch.Generator().manual_seed(3)))
    with pytest.raises(TypeError, match="not a state class of this checkpoint"):
        encode({"x": object()}, STATE_CLASSES)


def test_figures_and_held_out_views_are_written_without_following_links(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rrto_slam.config import load_config
    from rrto_slam.file_interface import save_figure
    from rrto_slam.novel_views import evaluate_views

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.symlink(victim, tmp_path / "trajectories.png")
    fig = plt.figure()
    save_figure(fig, tmp_path / "trajectories.png")
    plt.close(fig)
    assert victim.read_text() == "precious\n" and (tmp_path / "trajectories.png").read_bytes()[:4] == b"\x89PNG"
    run = tmp_path / "run"
    run.mkdir()
    os.symlink(tmp_path, run / "novel_views")
    with pytest.raises(InputError, match="novel_views is a symbolic link"):
        evaluate_views(None, None, [], {}, load_config("fast"), run)


def test_links_at_the_names_of_the_tools_own_folders_are_removed_not_followed(run, seq, tmp_path, capsys):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("precious\n")
    os.symlink(victim, run / ".previous")  # where a replaced run is set aside
    assert main(["track", str(seq), "--out", str(run), "--overwrite", *FAST]) == 0
    assert sorted(p.name for p in victim.iterdir()) == ["keep.txt"] and not (run / ".previous").exists()
    _edit_meta(run, lambda m: m.update(status="interrupted"))
    os.symlink(victim, run / "novel_views")  # where --eval-views writes its images
    RunFolder(run).claim_existing().release()
    assert not (run / "novel_views").exists() and sorted(p.name for p in victim.iterdir()) == ["keep.txt"]
