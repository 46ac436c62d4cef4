"""The scripts in tools/ that the README's figures depend on."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_tool(script: str, *argv) -> tuple[int, str, str]:
    """``python tools/SCRIPT ARGV...``, run in this process (a new interpreter and torch's import cost seconds a
    call): (exit code, stdout, stderr)."""
    import contextlib
    import io
    import runpy

    out, err = io.StringIO(), io.StringIO()
    argv_before, path_before = sys.argv, list(sys.path)
    sys.argv = [str(ROOT / "tools" / script), *map(str, argv)]
    sys.path.insert(0, str(ROOT / "tools"))
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(sys.argv[0], run_name="__main__")
            except SystemExit as exc:
                if isinstance(exc.code, str):
                    print(exc.code, file=sys.stderr)
                code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    finally:
        sys.argv, sys.path[:] = argv_before, path_before
    return code, out.getvalue(), err.getvalue()


def test_frames_to_video_writes_the_colour_frames_only(tmp_path, synth_smooth):
    from rrto_slam.data import open_source

    out = tmp_path / "seq.mp4"
    code, stdout, err = run_tool("frames_to_video.py", synth_smooth, out, "--first", 2, "--last", 9)
    assert code == 0, err
    meta = json.loads(stdout.strip().splitlines()[-1])
    assert meta["frames"] == 8 and meta["size"] == [80, 60]
    video = open_source(out)
    assert len(video) == 8 and not video.has_depth and not video.has_poses
    frames = open_source(synth_smooth)
    diff = np.abs(video[0].rgb - frames[2].rgb).mean()  # frame 2 of the folder is the video's first (mp4v loss)
    assert diff < 0.03 and diff < np.abs(video[0].rgb - frames[6].rgb).mean()


def _tool(*argv):
    return _json_lines("bench_monocular.py", *argv)


def test_bench_monocular_steps_reads_the_scale_of_each_segment(tmp_path, synth_smooth):
    from rrto_slam.file_interface import read_tum_trajectory, write_tum_trajectory

    ts, poses = read_tum_trajectory(synth_smooth / "groundtruth.txt")
    half = poses.copy()
    half[:, :3, 3] *= 0.5
    (tmp_path / "run").mkdir()
    write_tum_trajectory(tmp_path / "run" / "trajectory.txt", ts, half)
    rows = _tool("steps", tmp_path / "run", "--gt", synth_smooth / "groundtruth.txt", "--segment", "4")
    assert [r["frames"] for r in rows] == [[0, 4], [4, 8], [8, 11]]
    assert all(abs(r["step_ratio"] - 0.5) < 1e-3 for r in rows)


def test_bench_monocular_pair_prefers_magsac():
    """The README's setting (160x120, pair (0, 5)); at 96x72 that pair is too narrow for either estimator."""
    rows = _tool("pair", "--thresholds", "1.0")
    best = {(r["flow"], r["pose"]): r for r in rows}
    assert best[("dis-full", "magsac")]["t_dir_err_deg"] < 2.0 < best[("dis-full", "ransac")]["t_dir_err_deg"]
    assert np.isfinite(best[("dis-full", "exact")]["depth_err_median"])


def test_depth_registration_tool_prefers_registered_depth(seven_scenes):
    lines = _json_lines("depth_registration.py", seven_scenes, "--frames", 1)
    assert [x["stage"] for x in lines] == ["recorded", "coarse", "fine"]
    assert lines[2]["score"] > lines[0]["score"] + 0.03
    assert 500 < lines[2]["focal_at_640"] < 560


def _reference_tool(*argv) -> list[dict]:
    code, out, err = run_tool("reference_check.py", *argv)
    assert code == 0, err
    return [json.loads(x) for x in out.splitlines()]


def test_reference_check_smoothness_and_fit(seven_scenes):
    (smooth,) = _reference_tool("smoothness", seven_scenes)
    assert smooth["frames"] == 300 and 0 < smooth["second_difference_mm_median"] <= smooth["p90"] <= smooth["max"]
    rows = _reference_tool("fit", seven_scenes, "--transitions", "2")
    assert [r["frame"] for r in rows] == [5, 10]
    for r in rows:
        assert 0 < r["colour_tracked"] < 0.2 and 0 < r["depth_mm_reference"] < 100
        assert r["cost_tracked"] <= r["cost_reference"]  # the tracker minimises this cost (colour and depth)


def test_reference_check_transitions_of_a_run(synth_smooth, tmp_path):
    from rrto_slam.cli import main

    assert main(["track", str(synth_smooth), "--out", str(tmp_path / "r"), "--variant", "rrto", "--max-frames", "4",
                 "--no-progress"]) == 0
    *rows, summary = _reference_tool("transitions", tmp_path / "r")
    assert [r["frame"] for r in rows] == [1, 2, 3]
    assert summary["check"] == "transitions_summary" and -1 <= summary["spearman_c_step"] <= 1
    assert all(0 <= r["error_cm"] < 0.5 * r["step_cm"] + 0.5 and r["c"] is not None for r in rows)
    assert all(0 <= r["error_deg"] < 1.0 for r in rows)  # a smooth synthetic path, tracked well
    assert summary["median_error_deg"] == pytest.approx(np.median([r["error_deg"] for r in rows]))
    assert summary["over_2_deg"] == 0 and summary["transitions"] == 3
    # RGB-D input keeps its metric scale: the alignment's scale is near 1 and the paths about as long
    assert summary["sim3_scale"] == pytest.approx(1.0, abs=0.1)
    assert summary["path_m"] == pytest.approx(summary["reference_path_m"], rel=0.2)
    spread = summary["reference_spread_cm"]  # the reference positions' standard deviation, widest axis first
    assert len(spread) == 3 and spread[0] >= spread[1] >= spread[2] >= 0 and spread[0] > 0
    # exact synthetic poses: every axis's step as the reference's; turns of a degree cannot tell a lever arm
    assert summary["axis_slope"] == pytest.approx([1.0, 1.0, 1.0], abs=0.2)
    assert max(summary["axis_error_rms_cm"]) < 0.5 and summary["lever_arm_cm"] is None
    *_, summary = _reference_tool("transitions", tmp_path / "r", "--over-deg", 0)
    assert summary["over_0_deg"] == 3  # every transition is off by more than nothing


def test_reference_check_pnp_scores_the_feature_start_alone(synth_smooth):
    *rows, summary = _reference_tool("pnp", synth_smooth, "--stride", 1, "--resolution", "80x60")
    assert [r["frame"] for r in rows] == list(range(1, 12))
    assert summary["check"] == "pnp_summary" and summary["estimated"] == summary["transitions"] == 11
    assert summary["median_error_cm"] < summary["median_step_cm"]  # exact depth and poses: the motion is found
    assert summary["median_error_deg"] < 0.5 and all(r["inliers"] >= 15 for r in rows)


def test_reference_check_scale_noise_reads_the_scale_translation_noise_gives(synth_smooth):
    rows = _reference_tool("scale-noise", synth_smooth, "--stride", 1, "--noise-cm", "0,3,10", "--draws", 10)
    assert [r["noise_cm"] for r in rows] == [0, 3, 10]
    assert rows[0]["sim3_scale_median"] == pytest.approx(1.0, abs=1e-6)  # the reference itself
    # more noise, a smaller scale: the chained path spreads wider than the reference
    assert rows[0]["sim3_scale_median"] > rows[1]["sim3_scale_median"] > rows[2]["sim3_scale_median"]
    assert all(r["p10"] <= r["sim3_scale_median"] <= r["p90"] for r in rows)


def _json_lines(script, *argv):
    code, out, err = run_tool(script, *argv)
    assert code == 0, err
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_stage_timeline_puts_each_stage_on_the_thread_it_ran_on(synth_smooth):
    """With ``overlap_stages`` the local fit and the backward solve run on the second thread, the forward solve,
    the map update and the window on the main one; shares of the wall clock, each thread's at most one."""
    (line,) = _json_lines("stage_timeline.py", synth_smooth, "--max-frames", 7, "--config", "fast")
    main, beside = line["threads"]["MainThread"], line["threads"]["rrto-beside"]
    assert line["frames_timed"] == 4 and line["wall_s"] > 0 and 0 <= line["outside_step"] < 0.5
    assert {"tracking", "mapping", "window"} <= set(main) and "local_model" not in main
    assert {"local_model", "backward_tracking"} <= set(beside) and "tracking" not in beside
    assert all(0 < t["busy"] <= 1.0 for t in (main, beside))
    assert abs(main["busy"] - sum(v for k, v in main.items() if k != "busy")) < 1e-3


def test_bench_tiles_times_each_tile_size_and_checks_the_image_is_the_same():
    lines = _json_lines("bench_tiles.py", "--width", 48, "--height", 36, "--tiles", "4,16", "--runs", 1, "--rounds", 1)
    assert [d["tile"] for d in lines] == [4, 16] and all(d["same_image"] for d in lines)
    assert all(d[k] > 0 for d in lines for k in ("forward_ms", "backward_ms", "pose_jvp_ms", "bin_ms"))


def test_bench_stages_times_each_part_compiled_and_reference():
    lines = _json_lines("bench_stages.py", "--width", 48, "--height", 36, "--runs", 2)
    parts = {(d["part"], d["kernels"]) for d in lines}
    for part in ("render", "linearise (colour JVP + depth differences)", "depth residuals at 13 poses", "depth order",
                 "gaze search: 24 warped turns", "L1 + SSIM loss, forward + backward"):
        assert {(part, "reference"), (part, "compiled")} <= parts
    assert {("window consistency gradient + Hessian", k) for k in ("autograd", "closed form")} <= parts
    assert all(d["ms"] > 0 for d in lines)


def test_bench_render_background_load_runs_beside_a_competing_process():
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_render.py"), "--backends", "cpu", "--width",
                          "48", "--height", "36", "--runs", "2", "--background-load", "1"], capture_output=True,
                         text=True, timeout=300)  # a process of its own: it sets torch's threads
    assert res.returncode == 0, res.stderr
    lines = [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1 and lines[0]["background_load"] == 1 and lines[0]["torch_threads"] == 1
    assert not [pid for pid in _pids_with("--load-loop")]  # the competing process ends with the benchmark


def _pids_with(arg: str) -> list[int]:
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if arg.encode() in cmdline.read_bytes().split(b"\0"):
                pids.append(int(cmdline.parent.name))
        except OSError:  # the process ended while we looked
            pass
    return pids


def test_bench_distortion_prints_a_line_per_sequence():
    lines = _json_lines("bench_distortion.py", "--width", 96, "--height", 72, "--track", "48x36", "--frames", 3,
                        "--runs", "pinhole,ignored")
    assert [x["sequence"] for x in lines] == ["pinhole", "ignored"]
    assert all(x["ate_rmse"] < 0.01 and x["seconds_per_frame"] > 0 for x in lines)
    assert lines[0]["fx"] < lines[1]["fx"]  # the undistortion's pinhole camera zooms out from the lens's centre


def test_bench_tracking_refuses_an_out_folder_that_holds_a_run(tmp_path, synth_smooth):
    """A run folder left by an earlier benchmark stops it before the first preset, not after minutes of it."""
    (tmp_path / "default").mkdir()
    (tmp_path / "default" / "run.json").write_text("{}")
    code, out, err = run_tool("bench_tracking.py", synth_smooth, "--presets", "fast,default", "--out", tmp_path)
    assert code == 2 and "already hold a run" in err and out == ""
    assert not (tmp_path / "fast").exists()


def test_bench_tracking_runs_a_preset_named_twice_in_a_folder_of_its_own(tmp_path, synth_smooth):
    """``--presets default,default`` measures the machine's noise: the second run goes to ``default-2``, which is
    planned (and checked for an earlier run) before anything runs."""
    (tmp_path / "default-2").mkdir()
    (tmp_path / "default-2" / "run.json").write_text("{}")
    code, _, err = run_tool("bench_tracking.py", synth_smooth, "--presets", "default,default", "--out", tmp_path)
    assert code == 2 and err.startswith(f"bench_tracking.py: {tmp_path / 'default-2'} already")
    assert not (tmp_path / "default").exists()


def test_bench_tracking_repeat_plans_each_round_and_summarises_the_ratio_within_rounds(tmp_path, synth_smooth):
    """``--repeat 2`` runs the list twice, alternating (so the second round's runs are planned, and checked, before
    anything runs), and its summary's speed-up is the median of each round's own ratio."""
    (tmp_path / "fast-2").mkdir()
    (tmp_path / "fast-2" / "run.json").write_text("{}")
    code, _, err = run_tool("bench_tracking.py", synth_smooth, "--presets", "default,fast", "--repeat", 2, "--out",
                            tmp_path)
    assert code == 2 and "fast-2" in err and not (tmp_path / "default").exists()
    tool = _bench_tracking_module()
    # round 1: 6.0 and 1.0 s/frame; round 2 (a slower machine): 9.0 and 2.0; round 3: 6.0 and 1.2
    lines = tool.summarise(["default-v1", "default"], [6.0, 1.0, 9.0, 2.0, 6.0, 1.2], 2)
    assert [d["preset"] for d in lines] == ["default-v1", "default"] and all(d["summary"] for d in lines)
    assert lines[1]["speedup_per_round"] == [6.0, 4.5, 5.0] and lines[1]["speedup_vs_first"] == 5.0
    assert (lines[1]["seconds_per_frame_median"], lines[1]["seconds_per_frame_min"], lines[1]["runs"]) == (1.2, 1.0, 3)
    assert lines[0]["speedup_vs_first"] == 1.0


def _bench_tracking_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_tracking", ROOT / "tools" / "bench_tracking.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="PRESET@REV checks out a revision of a git clone")
def test_bench_tracking_runs_a_preset_on_the_code_of_a_revision(tmp_path, synth_smooth, monkeypatch, capsys):
    """``--presets default@REV`` runs that preset on REV's code: a worktree of the repository at REV, whose package
    is the one ``python -m rrto_slam.cli`` imports there (the working folder comes first on the path), with the input
    and the run folder as absolute paths; the worktree is gone afterwards."""
    import os

    tool = _bench_tracking_module()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    calls, real_run = [], subprocess.run

    def fake_run(cmd, check=False, stdout=None, env=None, cwd=None):
        if cmd[0] == "git":  # the checkout itself is real
            return real_run(cmd, check=check, stdout=stdout)
        calls.append((cmd, env, cwd))
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True)
        (out / "run.json").write_text(json.dumps({"seconds_per_frame": 2.0 if cwd else 0.5, "variant": "rrto-graph",
                                                  "ate_rmse_sim3_m": 0.01, "frames_tracked": 2}))
        # what the command would import, run the way it is run
        where = real_run([sys.executable, "-c", "import rrto_slam; print(rrto_slam.__file__)"], env=env, cwd=cwd,
                         capture_output=True, text=True, check=True).stdout.strip()
        calls[-1] += (where,)

    monkeypatch.setattr(tool.subprocess, "run", fake_run)
    monkeypatch.chdir(ROOT)
    assert tool.main([str(synth_smooth.relative_to(ROOT) if synth_smooth.is_relative_to(ROOT) else synth_smooth),
                      "--presets", f"fast@{head[:10]},fast", "--max-frames", "2", "--out", str(tmp_path)]) == 0
    (warm, env, cwd, imported), (run, _, _, _), (plain, plain_env, plain_cwd, plain_imported) = calls
    tree = Path(cwd)
    assert imported.startswith(str(tree)) and env["PYTHONPATH"].split(os.pathsep)[0] == str(tree)
    assert "--max-frames" in warm and warm[warm.index("--max-frames") + 1] == "2"  # its kernels compiled first
    assert Path(run[run.index("--out") + 1]).is_absolute() and Path(run[4]).is_absolute()
    assert plain_cwd is None and plain_env is None and plain_imported.startswith(str(ROOT))
    assert not tree.exists() and str(tree) not in real_run(["git", "-C", str(ROOT), "worktree", "list"],
                                                            capture_output=True, text=True).stdout
    old, new = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert old["ate_rmse"] == 0.01 and new["speedup_vs_first"] == 4.0  # an older run.json's names read too


def test_bench_refine_times_each_resolution(synth_smooth, tmp_path):
    from rrto_slam.cli import main

    run = tmp_path / "run"
    assert main(["track", str(synth_smooth), "--out", str(run), "--resolution", "40x30", "--max-frames", "4",
                 "--config", "fast", "--no-progress", "--set", "local.max_iters=3"]) == 0
    lines = _json_lines("bench_refine.py", run, "--resolutions", "40x30,80x60", "--iters", 3)
    assert [d["resolution"] for d in lines] == ["40x30", "80x60"]
    assert all(d["iterations"] == 3 and d["seconds_per_iteration"] > 0 and d["peak_rss_mb"] > 0 for d in lines)
    assert lines[1]["gaussians"] > 2 * lines[0]["gaussians"]  # four times the pixels, lifted one per pixel


def test_reference_check_finds_a_lever_arm_between_reference_and_optical_centre():
    """Reference steps of a camera turning by 10-20 degrees, estimated as if the reference tracked a point 4 cm to
    the right of the optical centre: the fit finds the 4 cm and leaves no error; the slopes show z inflated."""
    import importlib.util

    import torch

    from rrto_slam.geometry import so3_exp

    spec = importlib.util.spec_from_file_location("reference_check", ROOT / "tools" / "reference_check.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    rng = np.random.default_rng(0)
    turns = so3_exp(torch.from_numpy(rng.normal(size=(30, 3)) * np.radians(10))).numpy()
    ref = rng.normal(size=(30, 3)) * 0.01
    arm = np.array([0.04, 0.0, 0.01])
    est = ref + (turns - np.eye(3)) @ arm
    out = tool._axes(est, ref, turns)
    assert out["lever_arm_cm"] == pytest.approx([4.0, 0.0, 1.0], abs=0.01)
    assert out["lever_arm_rms_cm"][0] > 0.1 and out["lever_arm_rms_cm"][1] < 1e-3
    inflated = tool._axes(ref * [1.0, 1.0, 1.7], ref, turns)
    assert inflated["axis_slope"] == pytest.approx([1.0, 1.0, 1.7])


def test_gn_steps_reads_where_the_cost_is_lowest_along_each_step(synth_smooth):
    """tools/gn_steps.py: per pair, three Gauss-Newton steps that shrink as the solve converges, the multiple of each
    step with the lowest cost, and the share of the target's depth the term compares (all of it with the spread
    off)."""
    every = _json_lines("gn_steps.py", synth_smooth, "--stride", 1, "--resolution", "80x60", "--pairs", "1,5",
                        "--set", "tracking.depth_edge=0")
    surfaces = _json_lines("gn_steps.py", synth_smooth, "--stride", 1, "--resolution", "80x60", "--pairs", "1,5")
    for rows in (every, surfaces):
        *pairs, summary = rows
        assert [p["frame"] for p in pairs] == [1, 5] and summary["pairs"] == 2
        assert all(p["step_px"][0] > p["step_px"][-1] for p in pairs)  # from off the pose back towards it
        assert all(b in (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0) for p in pairs for b in p["best"])
        assert 0.5 <= summary["median_parabola"] <= 4
    assert every[-1]["median_depth_kept"] == 1.0 and 0.5 < surfaces[-1]["median_depth_kept"] < 1.0


def _with_depth(seq: Path, out: Path, change) -> Path:
    """A copy of the synthetic sequence ``seq`` whose depth PNGs went through ``change`` (uint16 -> float array)."""
    import shutil

    import cv2

    shutil.copytree(seq, out)
    for png in sorted((out / "depth").glob("*.png")):
        depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(png), np.clip(np.round(change(depth)), 0, 65535).astype(np.uint16))
    return out


def test_reference_check_depth_bias_sees_a_bias_fixed_to_the_pixels_not_a_gain(tmp_path):
    """Exact synthetic depth and poses leave a residual of a few hundredths of a per cent (the nearest-pixel move);
    a gain on every pixel cancels; 5 % more depth on the left half of the image shows where points cross to the
    right half, whose first column then reads lower than the clean sequence's."""
    from rrto_slam.synthetic import write_sequence

    seq = tmp_path / "turns"
    write_sequence(seq, frames=12, width=80, height=60, seed=3, motion="turns", video=False)

    def grid(path):
        (row,) = _reference_tool("depth-bias", path, "--stride", 1, "--resolution", "80x60")
        assert row["check"] == "depth_bias" and row["pairs"] == 11 and row["pixels_compared"] > 40000
        return np.array(row["grid_pct"])

    clean = grid(seq)
    assert np.abs(clean).max() < 0.25
    gained = grid(_with_depth(seq, tmp_path / "gain", lambda d: 1.05 * d))
    assert gained == pytest.approx(clean, abs=0.05)

    def left_half(d):
        d[:, : d.shape[1] // 2] *= 1.05
        return d

    biased = grid(_with_depth(seq, tmp_path / "left", left_half))
    assert biased[:, 2].mean() < clean[:, 2].mean() - 0.1


def test_reference_check_corrected_track_divides_the_sensor_depth_by_the_map(tmp_path, synth_smooth):
    """A zero map leaves the run as plain `track` writes it; a uniform 25 % shrinks the metric path by as much."""
    import importlib.util

    from rrto_slam.cli import main
    from rrto_slam.evaluation import path_length
    from rrto_slam.run_folder import RunFolder

    spec = importlib.util.spec_from_file_location("reference_check", ROOT / "tools" / "reference_check.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    args = [str(synth_smooth), "--max-frames", "4", "--variant", "rrto", "--no-progress"]
    assert main(["track", *args, "--out", str(tmp_path / "plain")]) == 0
    np.save(tmp_path / "zero.npy", np.zeros((60, 80), np.float32))
    np.save(tmp_path / "quarter.npy", np.full((60, 80), 0.25, np.float32))
    assert tool.main(["corrected-track", str(tmp_path / "zero.npy"), "--", *args, "--out", str(tmp_path / "zero")]) == 0
    assert tool.main(["corrected-track", str(tmp_path / "quarter.npy"), "--gain", "1", "--", *args,
                      "--out", str(tmp_path / "quarter")]) == 0
    plain, zero, quarter = (RunFolder(tmp_path / n).trajectory()[1] for n in ("plain", "zero", "quarter"))
    assert np.array_equal(plain, zero)
    # the run's own frames at its own poses (no reference): a well tracked synthetic run leaves little residual
    (own,) = _reference_tool("depth-bias", "--run", tmp_path / "plain", "--stride", 1)
    assert own["pairs"] == 3 and own["pixels_compared"] > 10000 and np.abs(own["grid_pct"]).max() < 0.5
    code, _, err = run_tool("reference_check.py", "depth-bias", synth_smooth, "--run", tmp_path / "plain")
    assert code == 2 and "one of the two" in err
    assert path_length(quarter) == pytest.approx(path_length(plain) / 1.25, rel=0.05)
    np.save(tmp_path / "small.npy", np.zeros((30, 40), np.float32))
    with pytest.raises(SystemExit, match="a 40x30 map for 80x60 depth frames"):
        tool.main(["corrected-track", str(tmp_path / "small.npy"), "--", *args, "--out", str(tmp_path / "small")])


def test_bench_monocular_synthetic_scores_each_scene_and_its_scale_drift():
    """A line per run (RGB-D, the video with and without landmarks) of each scene; the scale drift is zero for
    steps in proportion to the reference's and one where the last third's steps are twice as long."""
    import importlib.util

    lines = _json_lines("bench_monocular.py", "synthetic", "--scenes", "deep", "--frames", 4, "--size", "96x72",
                        "--track", "48x36")
    assert [(d["scene"], d["run"]) for d in lines] == [("deep", "rgbd"), ("deep", "video"),
                                                       ("deep", "video-no-landmarks")]
    assert all(d["ate"] >= 0 and d["scale_drift"] >= 0 for d in lines)
    spec = importlib.util.spec_from_file_location("bench_monocular", ROOT / "tools" / "bench_monocular.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    ref = np.tile(np.eye(4), (10, 1, 1))
    ref[:, 0, 3] = np.arange(10) * 0.1
    est = ref.copy()
    est[:, :3, 3] *= 2.0  # one scale for the whole run is free
    assert tool.scale_drift(est, ref) == pytest.approx(0.0)
    est[:, 0, 3] = np.r_[np.arange(7) * 0.1, 0.6 + np.arange(1, 4) * 0.2]  # the last third's 3 steps twice as long
    assert tool.scale_drift(est, ref) == pytest.approx(1.0)


def test_bench_sizes_tracks_the_large_video_and_its_smaller_copy(tmp_path):
    """Both videos tracked with no options, every rendered frame (held over the stride), the time ratio printed."""
    (line,) = _json_lines("bench_sizes.py", "--frames", 12, "--width", 96, "--height", 54, "--small", 64,
                          "--keep", tmp_path)
    assert line["large"]["video"] == [96, 54] and line["small"]["video"] == [64, 36]
    assert line["large"]["tracked"] == line["small"]["tracked"] == 12
    assert line["time_ratio"] == pytest.approx(line["large"]["seconds"] / line["small"]["seconds"], rel=0.01)
    assert line["large"]["ate_m"] >= 0 and line["large"]["stages"]["tracking"] > 0


def test_bench_eta_reads_the_bar_and_the_true_remaining_time(tmp_path):
    from rrto_slam.synthetic import write_sequence

    write_sequence(tmp_path / "seq", frames=4, width=64, height=48, seed=0)
    (line,) = _json_lines("bench_eta.py", tmp_path / "seq" / "video.mp4", "--after", 1)
    assert line["frames"] == 4 and line["at_frame"] == 2 and line["eta_s"] is not None
    assert 0 < line["true_remaining_s"] < line["total_s"]
    assert line["error"] == pytest.approx((line["eta_s"] - line["true_remaining_s"]) / line["true_remaining_s"],
                                          abs=1e-3)
