"""``rrto-slam compare`` at a tiny size: two variants, the Open3D and COLMAP reference rows."""

import json

import numpy as np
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


@pytest.fixture(scope="module")
def colmap_sequence(tmp_path_factory):
    """12 synthetic frames at 320x240, every fourth pose of a 48-frame path (enough baseline for COLMAP's initial
    pair); the frames at positions 5 and 11 are blank, so COLMAP cannot register them."""
    import cv2

    from rrto_slam.synthetic import write_sequence

    seq = tmp_path_factory.mktemp("colmap") / "seq"
    write_sequence(seq, frames=12, width=320, height=240, seed=0, video=False, speed=4)
    for native in (5, 11):
        cv2.imwrite(str(seq / "rgb" / f"{native:06d}.png"), np.full((240, 320, 3), 128, np.uint8))
    return seq


def src_native_fx(path) -> float:
    from rrto_slam.data import open_source

    return open_source(path).native_intrinsics.fx


@pytest.mark.slow
def test_compare_with_colmap_scores_what_colmap_registered(colmap_sequence, tmp_path, capsys):
    import pycolmap

    from rrto_slam.data import open_source

    out = tmp_path / "cmp"
    assert main(["compare", str(colmap_sequence), "--variants", "photometric", "--resolution", "160x120",
                 "--config", "fast", "--out", str(out), "--with-colmap", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    rows = {r["variant"]: r for r in json.loads((out / "compare.json").read_text())}
    row = rows["colmap"]
    # the blank frames are missing from the row, not filled in: 10 of 12 registered, scored on those 10
    assert row["registered"] == "10/12" and row["evaluated_frames"] == 10 and row["frames"] == 12
    assert row["colmap"] == {"size": [320, 240], "fixed_intrinsics": True, "registered": 10,  # native size
                             "focal_px": pytest.approx(src_native_fx(colmap_sequence), abs=0.01)}
    assert "| colmap |" in printed and "It registered 10 of 12 frames" in printed and "Sim(3)" in printed
    src = open_source(colmap_sequence, resolution=(160, 120))
    ref = src.frame_references()
    path = sum(np.linalg.norm(ref[k + 1][:3, 3] - ref[k][:3, 3]) for k in range(len(ref) - 1))
    assert row["ate_rmse"] < 0.005 * path and row["seconds_per_frame"] > 0
    # what COLMAP made is kept: its trajectory (registered frames only, at their timestamps) and its model
    ts, poses = read_tum_trajectory(out / "colmap" / "trajectory.txt")
    registered = [k for k in range(12) if k not in (5, 11)]
    assert np.allclose(ts, np.asarray(src.timestamps)[registered])
    model = pycolmap.Reconstruction(out / "colmap" / "sparse" / "0")
    assert model.num_reg_images() == 10
    cam = next(iter(model.cameras.values()))
    assert cam.model.name == "PINHOLE" and np.allclose(  # the input's camera, fixed, COLMAP's pixel centres
        cam.params, [src.native_intrinsics.fx, src.native_intrinsics.fy, src.native_intrinsics.cx + 0.5,
                     src.native_intrinsics.cy + 0.5])
    image = model.find_image_with_name("000000.png")
    w2c = np.eye(4)
    w2c[:3] = image.cam_from_world().matrix()
    assert np.allclose(np.linalg.inv(w2c), poses[0], atol=1e-6)
    assert (out / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_colmap_width_is_checked_and_keeps_the_aspect(synth_smooth):
    from rrto_slam.colmap_baseline import colmap_source
    from rrto_slam.data import open_source
    from rrto_slam.errors import InputError

    src = open_source(synth_smooth, resolution=(40, 30))
    assert colmap_source(src).resolution == (80, 60)  # native by default
    small = colmap_source(src, 64)
    assert small.resolution == (64, 48) and len(small) == len(src)
    assert np.allclose(small.intrinsics.K, src.native_intrinsics.scaled(64, 48).K)
    with pytest.raises(InputError, match="at least 16"):
        colmap_source(src, 8)


def test_colmap_keeps_known_intrinsics_fixed_and_estimates_guessed_ones(synth_smooth, tmp_path):
    import cv2

    from rrto_slam.colmap_baseline import colmap_options
    from rrto_slam.data import open_source

    known = open_source(synth_smooth)
    assert not known.intrinsics_guessed  # intrinsics.txt beside the frames
    reader, _, pipeline = colmap_options(known.intrinsics)
    i = known.intrinsics
    assert reader.camera_model == "PINHOLE" and not pipeline.ba_refine_focal_length
    assert np.allclose([float(v) for v in reader.camera_params.split(",")], [i.fx, i.fy, i.cx + 0.5, i.cy + 0.5])
    bare = tmp_path / "bare"
    bare.mkdir()
    for k in range(2):
        cv2.imwrite(str(bare / f"{k}.png"), np.full((60, 80, 3), 100 + k, np.uint8))
    assert open_source(bare).intrinsics_guessed  # no calibration anywhere: a field-of-view guess
    reader, _, pipeline = colmap_options(None)
    assert reader.camera_model != "PINHOLE" and reader.camera_params == "" and pipeline.ba_refine_focal_length
