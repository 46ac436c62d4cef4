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
