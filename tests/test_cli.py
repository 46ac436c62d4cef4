import json
import subprocess
import sys

from rrto_slam.cli import main


def test_synth_and_info(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "s"), "--frames", "3", "--width", "40", "--height", "30"]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "s"), "--stride", "2"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["source"] == "TUM RGB-D" and info["frames"] == 2 and info["depth"] and info["poses"]
    assert info["depth_source"] == "sensor"  # what track would use by default


def test_bad_input_is_one_line_and_exit_code_2(tmp_path):
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "info", str(tmp_path / "nothing")],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip() == f"rrto-slam: error: {tmp_path / 'nothing'}: no such file or folder"
    assert "Traceback" not in res.stderr


def test_impossible_intrinsics_message(tmp_path, capsys):
    main(["synth", "--out", str(tmp_path / "s"), "--frames", "2", "--width", "40", "--height", "30", "--no-video"])
    assert main(["info", str(tmp_path / "s"), "--intrinsics=-5,5,20,15"]) == 2
    assert "focal lengths must be positive" in capsys.readouterr().err


def test_eval_a_tum_file_against_a_reference(evo_trajectories, capsys):
    est = evo_trajectories / "freiburg1_xyz-rgbdslam.txt"
    gt = evo_trajectories / "freiburg1_xyz-groundtruth.txt"
    assert main(["eval", str(est), "--gt", str(gt), "--json", "--align", "se3"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "paper_ate", "paper_rpe_t", "paper_rpe_r",
                "pairs", "align"):
        assert key in out
    assert out["align"] == "se3" and out["pairs"] > 700 and 0 < out["ate_rmse"] < 0.1
    assert main(["eval", str(est), "--gt", str(gt)]) == 0
    assert "ATE RMSE (m)" in capsys.readouterr().out


def test_eval_against_a_seven_scenes_folder(seven_scenes, tmp_path, capsys):
    """The reference's own poses (not exactly orthonormal) evaluated against the folder: zero error."""
    from rrto_slam.data import open_source
    from rrto_slam.file_interface import write_tum_trajectory

    ts, poses = open_source(seven_scenes, stride=10).reference_poses()
    write_tum_trajectory(tmp_path / "gt.txt", ts, poses)
    assert main(["eval", str(tmp_path / "gt.txt"), "--gt", str(seven_scenes), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pairs"] == len(ts) and out["ate_rmse"] < 1e-4 and out["rpe_rot_rmse_deg"] < 1e-3


def test_eval_needs_a_reference_for_a_bare_file(tmp_path):
    (tmp_path / "t.txt").write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    res = subprocess.run([sys.executable, "-m", "rrto_slam.cli", "eval", str(tmp_path / "t.txt")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "give --gt" in res.stderr


def _track(*argv):
    return subprocess.run([sys.executable, "-m", "rrto_slam.cli", "track", *map(str, argv), "--no-progress"],
                          capture_output=True, text=True, timeout=300)


def test_one_frame_is_refused_before_any_output(tmp_path, synth_smooth):
    res = _track(synth_smooth, "--out", tmp_path / "run", "--max-frames", "1")
    assert res.returncode == 2
    assert res.stderr.strip().splitlines()[-1].endswith("1 frame(s) to track (after --stride / --max-frames); "
                                                        "tracking needs at least 2")
    assert not (tmp_path / "run").exists()


def test_a_bad_reference_pose_late_in_the_sequence_stops_the_run_before_it_starts(tmp_path, synth_smooth):
    import cv2
    import numpy as np

    for k in range(4):
        rgb = cv2.imread(str(synth_smooth / "rgb" / f"{k:06d}.png"))
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.color.png"), rgb)
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.depth.png"), np.full(rgb.shape[:2], 1500, np.uint16))
        pose = np.eye(4)
        if k == 3:
            pose[0, 0] = 1.3
        np.savetxt(tmp_path / f"frame-{k:06d}.pose.txt", pose)
    res = _track(tmp_path, "--out", tmp_path / "run")
    assert res.returncode == 2
    assert "frame-000003.pose.txt: rotation is not a rotation" in res.stderr
    assert len([ln for ln in res.stderr.splitlines() if "error" in ln]) == 1
    assert not (tmp_path / "run").exists()


def test_raw_depth_switches_7_scenes_to_the_depth_camera(seven_scenes, tmp_path, capsys):
    from rrto_slam.data import open_source
    from rrto_slam.file_interface import write_tum_trajectory
    from rrto_slam.run_folder import reopen_source, source_spec

    assert main(["info", str(seven_scenes), "--resolution", "160x120"]) == 0
    reg = json.loads(capsys.readouterr().out)
    assert main(["info", str(seven_scenes), "--resolution", "160x120", "--raw-depth"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert reg["depth_registered"] and not raw["depth_registered"]
    assert reg["intrinsics"].startswith("132.5") and raw["intrinsics"].startswith("146.25")
    # a run's source description carries the choice, so a resumed run or an export reopens the same source
    spec = source_spec(open_source(seven_scenes, stride=50, raw_depth=True))
    assert spec["options"] == {"raw_depth": True}
    assert reopen_source(spec).registration is None
    # eval --gt a 7-Scenes folder scores against the colour camera's poses unless told otherwise
    ts, poses = open_source(seven_scenes, stride=10, raw_depth=True).reference_poses()
    write_tum_trajectory(tmp_path / "depth_cam.txt", ts, poses)
    assert main(["eval", str(tmp_path / "depth_cam.txt"), "--gt", str(seven_scenes), "--raw-depth", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ate_rmse"] < 1e-4
    assert main(["eval", str(tmp_path / "depth_cam.txt"), "--gt", str(seven_scenes), "--json", "--align",
                 "none"]) == 0
    assert abs(json.loads(capsys.readouterr().out)["ate_rmse"] - 0.025) < 1e-6


def test_raw_depth_on_other_input_is_refused(tmp_path, capsys):
    main(["synth", "--out", str(tmp_path / "s"), "--frames", "2", "--width", "40", "--height", "30", "--no-video"])
    capsys.readouterr()
    assert main(["info", str(tmp_path / "s"), "--raw-depth"]) == 2
    assert "--raw-depth applies to 7-Scenes input only" in capsys.readouterr().err
