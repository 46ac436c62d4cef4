"""``rrto-slam compare`` at a tiny size: two variants and the Open3D reference row."""

import json

import pytest

from rrto_slam.cli import main
from rrto_slam.file_interface import read_tum_trajectory


def test_compare_two_variants_and_open3d(synth_smooth, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(synth_smooth), "--variants", "photometric,rrto", "--max-frames", "4",
                 "--config", "fast", "--out", str(out), "--with-open3d", "--no-progress"]) == 0
    assert "| photometric |" in capsys.readouterr().out
    rows = json.loads((out / "compare.json").read_text())
    assert [r["variant"] for r in rows] == ["photometric", "rrto", "open3d-hybrid"]
    for r in rows:
        assert r["ate_rmse"] < 0.01 and r["seconds_per_frame"] > 0
        assert r["psnr"] is None  # no held-out views asked for
    assert rows[0]["confidence_spearman_trans"] is None and rows[1]["confidence_spearman_trans"] is not None
    md = (out / "compare.md").read_text()
    assert "| variant | ATE (m) |" in md and md.count("\n| ") == 4  # header + 3 rows
    for name in ("trajectories.png", "confidence.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # every row can be re-evaluated from what was kept
    for sub in ("photometric", "rrto", "open3d"):
        assert len(read_tum_trajectory(out / sub / "trajectory.txt")[0]) == 4
    assert main(["eval", str(out / "rrto"), "--json"]) == 0
    # trajectory.txt holds the poses to 1e-6 m / 1e-9 of a quaternion
    assert json.loads(capsys.readouterr().out)["ate_rmse"] == pytest.approx(rows[1]["ate_rmse"], abs=2e-6)
