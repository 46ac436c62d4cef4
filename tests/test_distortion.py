"""Lens distortion: where it comes from (flag, intrinsics file, TUM benchmark, COLMAP camera), the undistortion of
every frame onto a pinhole camera, and a run that reopens its source with the same undistortion."""

import json

import numpy as np
import pytest

from rrto_slam.camera import Intrinsics, IntrinsicsError, Undistortion, parse_distortion, read_calibration
from rrto_slam.cli import main
from rrto_slam.data import open_source
from rrto_slam.file_interface import ColmapCamera
from rrto_slam.run_folder import reopen_source, source_spec
from rrto_slam.synthetic import camera_path, default_intrinsics, make_scene, render_view, write_sequence

LENS = (-0.3, 0.1, 0.001, -0.001, 0.0)


@pytest.fixture(scope="module")
def lens_sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("lens")
    write_sequence(out, frames=3, width=96, height=72, seed=1, video=False, distortion=LENS)
    return out


def test_frames_are_undistorted_onto_the_pinhole_camera(lens_sequence):
    src = open_source(lens_sequence)
    assert src.distortion == LENS
    assert np.allclose(src.input_intrinsics.K, default_intrinsics(96, 72).K, rtol=1e-9)
    und = Undistortion(src.input_intrinsics, LENS)
    assert src.intrinsics == und.camera
    # frame 1 undistorted against the same view rendered by that pinhole camera: only resampling differs
    pose = camera_path(3, 1, "smooth")[1]
    rgb_pin, depth_pin = render_view(make_scene(1), src.intrinsics, pose)
    frame = src[1]
    raw = open_source(lens_sequence, distortion=())[1]  # the same frame as recorded, through the lens
    assert raw.rgb.shape == frame.rgb.shape
    err, err_raw = np.abs(frame.rgb - rgb_pin).mean(), np.abs(raw.rgb - rgb_pin).mean()
    assert err < 0.3 * err_raw  # what is left is bilinear resampling of a textured image
    valid = frame.depth > 0
    assert valid.mean() > 0.99  # no blank border: the pinhole camera sees only what the lens saw
    assert np.median(np.abs(frame.depth[valid] - depth_pin[valid]) / depth_pin[valid]) < 0.01


def test_the_given_intrinsics_replace_the_calibration_and_its_distortion(lens_sequence):
    k = default_intrinsics(96, 72)
    src = open_source(lens_sequence, intrinsics=k)
    assert src.distortion is None and src.intrinsics == k
    src = open_source(lens_sequence, intrinsics=k, distortion=LENS)
    assert src.distortion == LENS and src.input_intrinsics == k


def test_a_run_reopens_its_source_with_the_same_undistortion(lens_sequence):
    src = open_source(lens_sequence, resolution=(48, 36))
    again = reopen_source(json.loads(json.dumps(source_spec(src))))
    assert again.distortion == src.distortion and again.intrinsics == src.intrinsics
    assert np.array_equal(again[2].rgb, src[2].rgb)
    # a run of a source without distortion reopens without any, whatever the folder's calibration says
    plain = reopen_source(source_spec(open_source(lens_sequence, distortion=())))
    assert plain.distortion is None


def test_tum_benchmark_folders_get_the_published_distortion(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_sequence(folder, frames=2, width=64, height=48, seed=0, video=False)
    (folder / "intrinsics.txt").unlink()
    src = open_source(folder)
    assert src.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    assert src.input_intrinsics.fx == pytest.approx(517.3 * 64 / 640)
    fr3 = tmp_path / "rgbd_dataset_freiburg3_office"
    write_sequence(fr3, frames=2, width=64, height=48, seed=0, video=False)
    (fr3 / "intrinsics.txt").unlink()
    assert open_source(fr3).distortion is None  # freiburg3's images are undistorted already


def test_intrinsics_file_with_a_distortion_line(tmp_path):
    f = tmp_path / "k.txt"
    f.write_text("500 0 320\n0 500 240\n0 0 1\n-0.1 0.01 0 0\n")
    cam, dist = read_calibration(f, 640, 480)
    assert (cam.fx, cam.cy) == (500, 240) and dist == (-0.1, 0.01, 0.0, 0.0)
    f.write_text("500 501 320 240\n0.2 -0.5 0.001 0.002 0.3\n")
    assert read_calibration(f, 640, 480) == (Intrinsics(500, 501, 320, 240, 640, 480), (0.2, -0.5, 0.001, 0.002, 0.3))
    f.write_text("500 501 320 240\n")
    assert read_calibration(f, 640, 480)[1] is None
    f.write_text("500 501 320 240\n0.2 -0.5 0.1\n")
    with pytest.raises(IntrinsicsError, match="4, 5 or 8 numbers"):
        read_calibration(f, 640, 480)


def test_distortion_flag(lens_sequence, tmp_path, capsys):
    assert parse_distortion("0,0,0,0") is None
    assert parse_distortion("-0.1 0.01 0 0 0.002") == (-0.1, 0.01, 0.0, 0.0, 0.002)
    for bad in ("1,2", "a,b,c,d", "1,2,3,nan"):
        with pytest.raises(IntrinsicsError):
            parse_distortion(bad)
    assert main(["info", str(lens_sequence), "--distortion", "0,0,0,0"]) == 0
    assert json.loads(capsys.readouterr().out)["distortion"] is None
    assert main(["info", str(lens_sequence)]) == 0
    assert json.loads(capsys.readouterr().out)["distortion"] == list(LENS)
    assert main(["info", str(lens_sequence), "--distortion", "1,2"]) == 2
    assert "4, 5 or 8 numbers" in capsys.readouterr().err
    with pytest.raises(IntrinsicsError, match="maps the image to no pinhole camera"):
        Undistortion(ColmapCamera(1, "PINHOLE", 640, 480, np.array([500.0, 501, 320, 240])).intrinsics(),
                     (-0.1, 0.02, 0.001, 0.002, 0.01, 0.1, 0.2, 0.3))


@pytest.mark.parametrize("model,params,expected", [
    ("SIMPLE_RADIAL", [500, 320, 240, -0.1], (-0.1, 0.0, 0.0, 0.0)),
    ("RADIAL", [500, 320, 240, -0.1, 0.02], (-0.1, 0.02, 0.0, 0.0)),
    ("OPENCV", [500, 501, 320, 240, -0.1, 0.02, 0.001, 0.002], (-0.1, 0.02, 0.001, 0.002)),
    ("FULL_OPENCV", [500, 501, 320, 240, -0.1, 0.02, 0.001, 0.002, 0.01, -0.05, 0.01, 0.002],
     (-0.1, 0.02, 0.001, 0.002, 0.01, -0.05, 0.01, 0.002)),
    ("PINHOLE", [500, 501, 320, 240], None),
    ("OPENCV", [500, 501, 320, 240, 0, 0, 0, 0], None),
    ("OPENCV_FISHEYE", [500, 501, 320, 240, 0.1, 0, 0, 0], None),
])
def test_colmap_camera_distortion_in_opencv_order(model, params, expected):
    cam = ColmapCamera(1, model, 640, 480, np.array(params, np.float64))
    assert cam.opencv_distortion() == expected
    if expected is not None:
        Undistortion(cam.intrinsics(), expected)  # OpenCV takes it


def test_undistorted_frames_are_the_pinhole_sequences_frames(tmp_path):
    """The same scene and path through a lens and through the pinhole camera its undistortion picks: at half the
    native size (as a camera's frames are tracked) the undistorted frames are the pinhole frames to a grey level
    and hundredths of a pixel, depth to 1e-4; as recorded they are not."""
    import cv2

    lens = (-0.3, 0.1, 0.001, -0.001, 0.0)
    write_sequence(tmp_path / "lens", frames=2, width=240, height=180, seed=3, video=False, distortion=lens)
    pinhole = Undistortion(default_intrinsics(240, 180), lens).camera
    write_sequence(tmp_path / "pinhole", frames=2, width=240, height=180, seed=3, video=False, camera=pinhole)
    ref = open_source(tmp_path / "pinhole", resolution=(120, 90))[1]
    und = open_source(tmp_path / "lens", resolution=(120, 90))[1]
    raw = open_source(tmp_path / "lens", resolution=(120, 90), distortion=())[1]
    assert np.abs(und.rgb - ref.rgb).mean() < 1.5 / 255 < 0.1 * np.abs(raw.rgb - ref.rgb).mean()
    gray = [cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) for f in (ref, und)]
    assert np.hypot(*cv2.phaseCorrelate(*gray)[0]) < 0.05
    assert np.median(np.abs(und.depth - ref.depth) / ref.depth) < 1e-4 and (und.depth > 0).all()


@pytest.mark.slow
def test_tracking_through_a_lens_matches_the_pinhole_sequence(tmp_path):
    """``synth --distortion`` tracked with undistortion scores within 10 % of the same scene and path seen by the
    pinhole camera the undistortion picks; tracked with the distortion ignored, the turns come out worse. Native
    240x180 tracked at 120x90, as a camera's frames are tracked below their size."""
    from rrto_slam.config import load_config
    from rrto_slam.evaluation import evaluate_frames
    from rrto_slam.pipeline import track_sequence

    lens = (-0.3, 0.1, 0.001, -0.001, 0.0)
    write_sequence(tmp_path / "lens", frames=8, width=240, height=180, seed=3, video=False, distortion=lens)
    pinhole = Undistortion(default_intrinsics(240, 180), lens).camera
    write_sequence(tmp_path / "pinhole", frames=8, width=240, height=180, seed=3, video=False, camera=pinhole)
    cfg = load_config("fast", variant="rrto")
    scores = {}
    for name, folder, options in (("pinhole", "pinhole", {}), ("lens", "lens", {}),
                                  ("ignored", "lens", {"distortion": ()})):
        src = open_source(tmp_path / folder, resolution=(120, 90), **options)
        res = track_sequence(src, cfg, None, progress=False)
        m = evaluate_frames(res.poses_c2w, res.gt_c2w)
        scores[name] = (m["ate_rmse"], m["rpe_rot_rmse_deg"])
    (ate_p, rot_p), (ate_l, rot_l), (_, rot_i) = scores["pinhole"], scores["lens"], scores["ignored"]
    assert abs(ate_l - ate_p) <= 0.1 * ate_p and abs(rot_l - rot_p) <= 0.1 * rot_p, scores
    assert rot_i > 1.1 * rot_p, scores


def test_a_run_through_a_lens_exports_the_pinhole_camera_and_undistorted_images(lens_sequence, tmp_path):
    import cv2

    from rrto_slam.export import export_run
    from rrto_slam.file_interface import read_colmap_model

    run = tmp_path / "run"
    assert main(["track", str(lens_sequence), "--variant", "photometric", "--config", "fast", "--out", str(run),
                 "--no-progress"]) == 0
    src = open_source(lens_sequence)
    export_run(run, "colmap", tmp_path / "colmap")
    model = read_colmap_model(tmp_path / "colmap" / "sparse" / "0")
    cam = model.cameras[1]
    assert cam.model == "PINHOLE"  # the undistorted camera, no distortion left to model
    assert np.allclose(cam.intrinsics().K, src.intrinsics.K, rtol=1e-7) and src.distortion == LENS
    first = cv2.cvtColor(cv2.imread(str(tmp_path / "colmap" / "images" / model.images[0].name)), cv2.COLOR_BGR2RGB)
    assert np.abs(first / 255.0 - src[0].rgb).max() <= 0.5 / 255 + 1e-6  # the undistorted frame, as tracked
