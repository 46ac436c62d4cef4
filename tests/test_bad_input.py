"""Bad input, busy folders and full disks (the README's "Exit codes"): one line naming the problem and the file,
exit 2 for bad input and 1 for a run stopped part-way, and nothing already on disk lost."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rrto_slam.cli import main
from rrto_slam.errors import DiskFullError, InputError, RrtoError
from rrto_slam.run_folder import RunFolder

CLI = [sys.executable, "-m", "rrto_slam.cli"]
FAST = ["--config", "fast", "--no-progress", "--set", "local.max_iters=3", "--set", "mapping.replay_iters=1"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (bookkeeping .lock aside), by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def _error_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("rrto-slam: error:")]
    assert len(err) == 1, err
    return err[0]


@pytest.fixture
def finished(done, tmp_path) -> Path:
    """A copy of the finished run the test may try to damage."""
    run = tmp_path / "run"
    shutil.copytree(done, run)
    return run


def _copy_seq(seq: Path, dest: Path) -> Path:
    shutil.copytree(seq, dest)
    return dest


# -- 1. data loss ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad, names", [
    (["--depth", "network:nosuchmodel"], "nosuchmodel"),
    (["--depth", "lidar"], "depth: 'lidar' is not a depth source"),
    (["--set", "tracking.solver=sgd"], "tracking.solver"),
    (["--set", "tracking.pyramid=[4, 0]"], "tracking.pyramid"),
    (["--set", "reliability.backward_init=forward"], "reliability.backward_init"),
    (["--set", "window.size=1"], "window.size"),
])
def test_every_check_runs_before_a_finished_run_is_touched(seq, finished, capsys, bad, names):
    before = _snapshot(finished)
    assert main(["track", str(seq), "--out", str(finished), "--overwrite", *FAST, *bad]) == 2
    assert names in _error_line(capsys)
    assert _snapshot(finished) == before


def test_a_finished_run_is_replaced_only_with_overwrite(seq, finished, capsys):
    before = _snapshot(finished)
    assert main(["track", str(seq), "--out", str(finished), *FAST]) == 2
    line = _error_line(capsys)
    assert str(finished) in line and "complete run" in line and "--overwrite" in line
    assert _snapshot(finished) == before
    assert main(["track", str(seq), "--out", str(finished), *FAST, "--seed", "3", "--overwrite"]) == 0
    meta = json.loads((finished / "run.json").read_text())
    assert meta["status"] == "complete" and meta["config"]["seed"] == 3
    assert not (finished / ".previous").exists()


def test_a_failed_start_with_overwrite_leaves_the_previous_run(seq, finished, monkeypatch):
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import Tracker, track_sequence

    before = _snapshot(finished)

    def broken(self, *args, **kwargs):
        raise RuntimeError("the first frame failed")

    monkeypatch.setattr(Tracker, "step", broken)
    with pytest.raises(RrtoError, match="tracking stopped after 0 of 5 frames"):
        track_sequence(open_source(seq), load_config("fast"), finished, progress=False, overwrite=True)
    assert _snapshot(finished) == before
    assert not (finished / ".previous").exists()


@pytest.mark.parametrize("what", ["user files", "the input itself"])
def test_a_folder_that_is_not_a_run_is_refused(seq, tmp_path, capsys, what):
    folder = _copy_seq(seq, tmp_path / "input") if what == "the input itself" else tmp_path / "mine"
    if what == "user files":
        folder.mkdir()
        (folder / "notes.txt").write_text("my thesis\n")
        (folder / "trajectory.txt").write_text("precious\n")
    before = _snapshot(folder)
    assert main(["track", str(tmp_path / "input" if what == "the input itself" else seq), "--out", str(folder),
                 "--overwrite", *FAST]) == 2
    assert "is not an rrto-slam run folder" in _error_line(capsys)
    assert _snapshot(folder) == before


# -- 2. one run per folder --------------------------------------------------------------------------------------

def test_a_folder_in_use_is_refused_with_the_holders_pid(seq, finished):
    before = _snapshot(finished)
    holder = RunFolder(finished).claim_existing()  # this process holds the lock, as a running track would
    try:
        for argv in (["track", str(seq), "--out", str(finished), "--overwrite", *FAST],
                     ["track", "--resume", str(finished), "--no-progress"]):
            res = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=300)
            assert res.returncode == 2, res.stderr
            assert res.stderr.strip().splitlines()[-1] == (f"rrto-slam: error: {finished} is in use by process "
                                                           f"{os.getpid()}")
            assert "Traceback" not in res.stderr
    finally:
        holder.release()
    assert _snapshot(finished) == before


def test_a_killed_holder_leaves_no_stale_lock(finished):
    code = ("import sys, time; from rrto_slam.run_folder import RunFolder; RunFolder(sys.argv[1]).claim_existing(); "
            "print('locked', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(finished)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        assert RunFolder(finished).holder() == proc.pid
        with pytest.raises(InputError, match=f"in use by process {proc.pid}"):
            RunFolder(finished).claim_existing()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert RunFolder(finished).holder() is None
    RunFolder(finished).claim_existing().release()


# -- 3. full disk, 4. SIGTERM ---------------------------------------------------------------------------------

def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_ends_in_one_line_and_a_failed_run(seq, tmp_path):
    full = tmp_path / "full"
    if not _mount_tmpfs(full, "64k"):  # room for run.json and the trajectory, not for gaussians.ply (82 kB)
        pytest.skip("needs root to mount a small tmpfs (the patched-write test below covers the logic)")
    try:
        res = subprocess.run(CLI + ["track", str(seq), "--out", str(full / "run"), *FAST, "--set",
                                    "checkpoint_every=0"], capture_output=True, text=True, timeout=300)
        assert res.returncode == 1, res.stderr
        line = res.stderr.strip().splitlines()[-1]
        assert line.startswith(f"rrto-slam: error: no space left on {full} while writing {full / 'run'}/"), line
        assert "Traceback" not in res.stderr
        assert json.loads((full / "run" / "run.json").read_text())["status"] == "failed"
        assert not [p for p in (full / "run").iterdir() if p.name.endswith(".tmp")]
    finally:
        subprocess.run(["umount", str(full)], check=True)


def test_a_full_disk_keeps_the_last_checkpoint_and_the_run_resumes(seq, tmp_path, monkeypatch):
    import rrto_slam.pipeline as pipeline
    import rrto_slam.run_folder as run_folder
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.file_interface import atomic_write

    def ply_on_a_full_disk(path, cloud, frames=None):
        with atomic_write(path, "wb") as f:
            f.write(b"ply\n")
            raise OSError(errno.ENOSPC, "No space left on device")

    run = tmp_path / "run"
    cfg = load_config("fast", ["local.max_iters=3", "mapping.replay_iters=1", "checkpoint_every=2"])
    monkeypatch.setattr(run_folder, "write_gaussian_ply", ply_on_a_full_disk)
    with pytest.raises(DiskFullError, match=r"no space left on .* while writing .*gaussians\.ply \(tracking stopped "
                                            r"after 5 of 5 frames; its last checkpoint is kept"):
        pipeline.track_sequence(open_source(seq), cfg, run, progress=False)
    assert json.loads((run / "run.json").read_text())["status"] == "failed"
    assert (run / "checkpoint.pt").is_file() and not (run / "gaussians.ply").exists()
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]
    assert RunFolder(run).holder() is None
    monkeypatch.undo()
    result = pipeline.resume_run(run, progress=False)
    assert result.summary["status"] == "complete" and result.summary["frames_tracked"] == 5
    assert (run / "gaussians.ply").is_file() and not (run / "checkpoint.pt").exists()


def test_sigterm_stops_a_run_as_ctrl_c_does(seq, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(CLI + ["track", str(seq), "--out", str(run), "--no-progress", "--checkpoint-every", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (run / "checkpoint.pt").is_file():
        assert proc.poll() is None and time.time() - t0 < 300, "the run ended before a checkpoint"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=300)[1]
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "rrto-slam: terminated"
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    assert (run / "checkpoint.pt").is_file()


# -- 5. one-line errors instead of tracebacks -----------------------------------------------------------------

@pytest.mark.parametrize("argv, names", [
    (["eval", "{run}", "--delta", "0"], "--delta 0"),
    (["eval", "{run}", "--delta", "40"], "--delta 40: the trajectory has 5 matched poses"),
    (["eval", "{run}", "--max-diff", "-1"], "--max-diff -1.0"),
    (["export", "{run}", "--format", "tum", "--out", "{existing}"], "already exists"),
    (["export", "{run}", "--format", "colmap", "--out", "{existing}"], "already exists"),
    (["synth", "--out", "{tmp}/s", "--frames", "0"], "--frames 0"),
    (["synth", "--out", "{existing}", "--frames", "3"], "is a file"),
])
def test_bad_arguments_are_one_line(finished, tmp_path, capsys, argv, names):
    existing = tmp_path / "existing.txt"
    existing.write_text("keep me\n")
    argv = [a.format(run=finished, existing=existing, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    assert names in _error_line(capsys)
    assert existing.read_text() == "keep me\n"


def test_numba_cache_falls_back_to_a_writable_folder(tmp_path):
    from rrto_slam import numba_cache_dir

    assert numba_cache_dir(str(tmp_path / "pkg"), str(tmp_path / "home")) is None  # its own places work
    fallback = numba_cache_dir("/pkg", "/nonexistent", writable=lambda folder: False)
    assert fallback is not None and fallback.startswith(os.path.join(os.path.dirname(fallback), "rrto-slam-numba"))
    code = "import rrto_slam.render, os; print(os.environ['NUMBA_CACHE_DIR'])"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == str(tmp_path / "cache")  # a user's choice is kept


# -- 6, 10, 11. every frame's files checked up front ------------------------------------------------------------

def _tum_depth(folder: Path, k: int) -> Path:
    return folder / "depth" / f"{k:06d}.png"


@pytest.mark.parametrize("damage, names", [
    ("missing depth", "depth/000003.png: image file missing"),
    ("depth size", "depth/000003.png: depth is 20x15 but colour is 40x30"),
    ("8-bit depth", "depth/000003.png: depth must be a 16-bit single-channel PNG"),
    ("missing colour", "rgb/000002.png: image file missing"),
    ("truncated colour", "rgb/000002.png: the image is truncated"),
])
def test_tum_frames_are_checked_before_the_run(seq, tmp_path, capsys, damage, names):
    folder = _copy_seq(seq, tmp_path / "seq")
    depth, colour = _tum_depth(folder, 3), folder / "rgb" / "000002.png"
    if damage == "missing depth":
        depth.unlink()
    elif damage == "depth size":
        cv2.imwrite(str(depth), np.full((15, 20), 5000, np.uint16))
    elif damage == "8-bit depth":
        cv2.imwrite(str(depth), (cv2.imread(str(depth), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))
    elif damage == "missing colour":
        colour.unlink()
    else:
        colour.write_bytes(colour.read_bytes()[:-40])
    assert main(["track", str(folder), "--out", str(tmp_path / "run"), *FAST]) == 2
    assert names in _error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_a_truncated_jpeg_in_an_image_folder_is_refused(seq, tmp_path, capsys):
    folder = tmp_path / "images"
    folder.mkdir()
    for k in range(4):
        cv2.imwrite(str(folder / f"{k:03d}.jpg"), cv2.imread(str(seq / "rgb" / f"{k:06d}.png")))
    data = (folder / "002.jpg").read_bytes()
    (folder / "002.jpg").write_bytes(data[: len(data) * 2 // 3])
    assert main(["track", str(folder), "--out", str(tmp_path / "run"), *FAST]) == 2
    assert "002.jpg: the image is truncated" in _error_line(capsys)


# -- 7. videos that do not decode to the end --------------------------------------------------------------------

def test_a_video_whose_frames_do_not_decode_is_refused_before_the_run(seq, tmp_path, capsys):
    data = bytearray((seq / "video.mp4").read_bytes())
    moov, mdat = data.find(b"moov"), data.find(b"mdat")
    data[mdat + (moov - mdat) // 2: moov - 8] = bytes(moov - 8 - mdat - (moov - mdat) // 2)  # zero the last frames
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(data))
    assert main(["info", str(bad)]) == 2  # the header is intact, but info counts the frames as track does
    assert f"{bad}: frame 4 does not decode" in _error_line(capsys)
    assert main(["track", str(bad), "--out", str(tmp_path / "run"), *FAST]) == 2
    line = _error_line(capsys)
    assert f"{bad}: frame 4 does not decode" in line and "--max-frames" in line
    assert not (tmp_path / "run").exists()


# -- 8. a depth frame without a valid pixel ---------------------------------------------------------------------

def test_a_depth_frame_without_a_valid_pixel_is_tracked_on_colour(seq, tmp_path, caplog):
    folder = _copy_seq(seq, tmp_path / "seq")
    cv2.imwrite(str(_tum_depth(folder, 2)), np.zeros((30, 40), np.uint16))
    with caplog.at_level("WARNING"):
        assert main(["track", str(folder), "--out", str(tmp_path / "run"), *FAST]) == 0
    assert any("depth/000002.png: the depth frame has no valid pixel" in r.getMessage() for r in caplog.records)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["frames_tracked"] == 5


# -- 9. config values validated when loaded ---------------------------------------------------------------------

@pytest.mark.parametrize("override, names", [
    ("tracking.solver=sgd", "tracking.solver: 'sgd' is not one of gn, adam"),
    ("reliability.backward_init=x", "reliability.backward_init: 'x' is not one of identity, inverse_init"),
    ("tracking.pyramid=[2, -1]", "tracking.pyramid"),
    ("tracking.gn_iters=[3]", "tracking.gn_iters: an iteration cap for each level"),
    ("reliability.tau_c=1.5", "reliability.tau_c: 1.5 is out of range (allowed: [0, 1])"),
    ("graph.base_sigmas=[0.1, 0.1]", "graph.base_sigmas"),
    ("backend=vulkan", "backend: 'vulkan' is not one of auto, torch, cpu, gsplat"),
    ("depth=network:", "'network:' needs a model name"),
    ("device=tpu", "device: 'tpu'"),
    ("resolution=big", "resolution must look like 160x120"),
])
def test_config_values_are_validated_when_loaded(override, names):
    from rrto_slam.config import load_config

    with pytest.raises(InputError) as info:
        load_config("default", [override])
    assert names in str(info.value)


# -- 12. one rule per pose format ---------------------------------------------------------------------------------

def test_tum_lines_need_eight_columns_and_unit_quaternions(tmp_path):
    from rrto_slam.file_interface import read_tum_trajectory

    path = tmp_path / "t.txt"
    path.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1 7\n")
    with pytest.raises(InputError, match=r"t\.txt:2: expected 8 columns .* found 9"):
        read_tum_trajectory(path)
    path.write_text("0 0 0 0 0 0 0 0.95\n")
    with pytest.raises(InputError, match=r"t\.txt:1: quaternion norm 0\.9500 is not 1"):
        read_tum_trajectory(path)


def test_colmap_quaternions_follow_the_tum_rule(tmp_path):
    from rrto_slam.file_interface import read_colmap_model

    (tmp_path / "cameras.txt").write_text("1 PINHOLE 40 30 50 50 20 15\n")
    (tmp_path / "images.txt").write_text("1 0.95 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(InputError, match=r"images\.txt:1: quaternion norm 0\.9500 is not 1"):
        read_colmap_model(tmp_path)


@pytest.mark.parametrize("pose, names", [
    (np.diag([1.0, 1.0, 1.0, 2.0]), "the last row of a pose must be 0 0 0 1, found 0 0 0 2"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "the rotation is a reflection (det R = -1)"),
])
def test_seven_scenes_poses(seq, tmp_path, pose, names):
    from rrto_slam.data import open_source

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.color.png"), cv2.imread(str(seq / "rgb" / f"{k:06d}.png")))
        np.savetxt(tmp_path / f"frame-{k:06d}.pose.txt", pose if k == 2 else np.eye(4))
    with pytest.raises(InputError) as info:
        open_source(tmp_path).reference_poses()
    assert "frame-000002.pose.txt" in str(info.value) and names in str(info.value)


# -- 13. eval ---------------------------------------------------------------------------------------------------

def test_duplicate_timestamps_with_different_poses_are_refused(finished, tmp_path, capsys):
    est = tmp_path / "est.txt"
    est.write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n0.1 0.5 0 0 0 0 0 1\n")
    assert main(["eval", str(est), "--gt", str(finished / "trajectory.txt")]) == 2
    assert "est.txt:3 and line 4: timestamp 0.100000 appears twice with different poses" in _error_line(capsys)


# -- 14. runs that failed or are still going --------------------------------------------------------------------

def test_export_of_a_failed_run_warns_how_many_frames_it_holds(finished, tmp_path, caplog):
    meta = json.loads((finished / "run.json").read_text())
    meta.update(status="failed", frames_total=9)
    (finished / "run.json").write_text(json.dumps(meta))
    with caplog.at_level("WARNING"):
        assert main(["export", str(finished), "--format", "tum", "--out", str(tmp_path / "t.txt")]) == 0
    assert any("the run is failed and holds 5 of 9 frames" in r.getMessage() for r in caplog.records)


def test_eval_and_export_of_a_running_run_say_so(finished, tmp_path, capsys):
    meta = json.loads((finished / "run.json").read_text())
    (finished / "run.json").write_text(json.dumps({**meta, "status": "running"}))
    holder = RunFolder(finished).claim_existing()
    try:
        assert main(["eval", str(finished)]) == 2
        assert f"{finished}: the run is still going (process {os.getpid()})" in _error_line(capsys)
    finally:
        holder.release()
    assert main(["export", str(finished), "--format", "tum", "--out", str(tmp_path / "t.txt")]) == 2
    assert "the run did not finish" in _error_line(capsys)


# -- 15. no OpenCV / FFmpeg noise -------------------------------------------------------------------------------

def test_a_broken_video_is_one_line_on_stderr(seq, tmp_path):
    bad = tmp_path / "cut.mp4"
    bad.write_bytes((seq / "video.mp4").read_bytes()[:3000])  # no moov atom
    res = subprocess.run(CLI + ["info", str(bad)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"rrto-slam: error: {bad}: not a readable video (OpenCV could not "
                                               "decode a frame)"]


# -- export after --eval-views ----------------------------------------------------------------------------------

def test_export_after_eval_views_writes_each_frame_under_its_own_pose(tmp_path):
    from rrto_slam.synthetic import write_sequence

    seq = tmp_path / "seq"
    write_sequence(seq, frames=7, width=40, height=30, seed=2, motion="smooth", video=False)
    run = tmp_path / "run"
    assert main(["track", str(seq), "--out", str(run), *FAST, "--eval-views"]) == 0
    assert main(["export", str(run), "--format", "colmap", "--out", str(tmp_path / "colmap")]) == 0
    images = tmp_path / "colmap" / "images"
    assert len(list(images.iterdir())) == 6  # frame 4 was held out
    assert RunFolder(run).held_out_positions() == [4] and RunFolder(run).tracked_indices() == [0, 1, 2, 3, 5, 6]
    for exported, source in ((3, 3), (4, 5), (5, 6)):  # from the held-out frame on, one source frame further
        got = cv2.imread(str(images / f"frame_{exported:06d}.png"))
        want = cv2.imread(str(seq / "rgb" / f"{source:06d}.png"))
        assert np.array_equal(got, want), (exported, source)


def test_compare_checks_every_run_folder_before_the_first_run(seq, done, tmp_path, capsys):
    out = tmp_path / "cmp"
    out.mkdir()
    shutil.copytree(done, out / "rrto")  # the second variant's folder holds a finished run
    before = _snapshot(out)
    assert main(["compare", str(seq), "--variants", "photometric,rrto", "--out", str(out), *FAST]) == 2
    assert f"{out / 'rrto'}: holds a complete run" in _error_line(capsys)
    assert _snapshot(out) == before and not (out / "photometric").exists()
    (out / "notes.txt").write_text("mine\n")
    assert main(["compare", str(seq), "--variants", "photometric", "--out", str(out), *FAST, "--overwrite"]) == 2
    assert "not a comparison's (notes.txt)" in _error_line(capsys)


def test_novel_view_images_that_cannot_be_written_are_named_and_the_run_completes(seq, tmp_path, monkeypatch, caplog):
    import rrto_slam.novel_views as novel_views
    from rrto_slam.config import load_config
    from rrto_slam.data import open_source
    from rrto_slam.errors import DiskFullError
    from rrto_slam.pipeline import track_sequence

    def full(path, mode="w"):  # the image's write on a full disk
        raise DiskFullError(path)

    monkeypatch.setattr(novel_views, "atomic_write", full)
    cfg = load_config("fast", ["local.max_iters=3", "mapping.replay_iters=1", "eval_views=true"])
    with caplog.at_level("WARNING"):
        result = track_sequence(open_source(seq), cfg, tmp_path / "run", progress=False)
    assert result.summary["status"] == "complete" and result.summary["novel_views"]["psnr"] > 0
    assert any("000004.render.png: could not write the image" in r.getMessage() for r in caplog.records)
