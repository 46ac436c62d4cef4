"""Rolling shutter: the synthetic generator's rows at their own times, the camera's turn measured from the frames
beside each one, the rectification maps, and a source (and a run) that rectifies every frame once."""

import json

import numpy as np
import pytest

from rrto_slam.camera import Intrinsics, Undistortion
from rrto_slam.cli import main
from rrto_slam.data import open_source
from rrto_slam.data.rolling_shutter import measure_angular_velocity, rectify_maps
from rrto_slam.errors import InputError
from rrto_slam.run_folder import reopen_source, source_spec
from rrto_slam.synthetic import FPS, camera_path, default_intrinsics, make_scene, render_view, write_sequence

READOUT = 1.0 / FPS


def _turn(path: np.ndarray, k: int) -> np.ndarray:
    """The reference angular velocity at frame k: the turn from frame k-1 to k+1 over two frame periods."""
    import torch

    from rrto_slam.geometry import so3_log

    rel = path[k - 1][:3, :3].T @ path[k + 1][:3, :3]
    return so3_log(torch.from_numpy(rel)).numpy() * FPS / 2


@pytest.fixture(scope="module")
def turning(tmp_path_factory):
    out = tmp_path_factory.mktemp("turns")
    write_sequence(out / "rs", frames=6, width=160, height=120, seed=2, motion="turns", video=False,
                   rolling_shutter=READOUT)
    write_sequence(out / "gs", frames=6, width=160, height=120, seed=2, motion="turns", video=False)
    return out


def test_rows_of_a_rolling_shutter_frame_are_seen_at_their_own_times(turning):
    """The generator's rolling shutter: the middle of the image is the global shutter's, the first and last rows
    are the views from the poses half a readout before and after."""
    from rrto_slam.synthetic import pose_at

    rs, gs = open_source(turning / "rs")[3], open_source(turning / "gs")[3]
    path, cam, scene = camera_path(6, 2, "turns"), default_intrinsics(160, 120), make_scene(2)
    mid = slice(59, 61)
    assert np.abs(rs.rgb[mid] - gs.rgb[mid]).mean() < 0.01
    early, _ = render_view(scene, cam, pose_at(path, 3 - 0.5 * READOUT * FPS))
    late, _ = render_view(scene, cam, pose_at(path, 3 + 0.5 * READOUT * FPS))
    for row, view in ((0, early), (-1, late)):  # 8-bit rounding apart, against a few levels for the global shutter
        assert np.abs(rs.rgb[row] - view[row]).mean() < 0.003 < 0.01 < np.abs(gs.rgb[row] - view[row]).mean()
    assert json.loads((turning / "rs" / "scene.json").read_text())["rolling_shutter"] == READOUT


def test_the_maps_without_a_turn_are_the_undistortion_maps():
    cam = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    lens = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    und = Undistortion(cam, lens)
    exact = rectify_maps(cam, lens, und.camera, np.zeros(3), 0.03, step=1)
    assert np.abs(exact[0] - und._maps[0]).max() < 1e-3 and np.abs(exact[1] - und._maps[1]).max() < 1e-3
    assert np.all(exact[2] == 1.0)
    grid = rectify_maps(cam, lens, und.camera, np.radians([10.0, 60.0, 5.0]), 0.03)
    turned = rectify_maps(cam, lens, und.camera, np.radians([10.0, 60.0, 5.0]), 0.03, step=1)
    assert np.abs(grid[0] - turned[0]).max() < 0.1 and np.abs(grid[1] - turned[1]).max() < 0.1
    # a pinhole camera yawing at 60 degrees a second, read out over 30 ms: the first and last rows are those of the
    # camera 0.9 degrees either way of the middle row's, so their centres are sampled f tan(0.9 deg) across
    pin = Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    mx, my, z_factor = rectify_maps(pin, None, pin, np.radians([0.0, 60.0, 0.0]), 0.03, step=1)
    expect = 500.0 * np.tan(np.radians(0.9))
    assert abs(mx[0, 320] - 320 - expect) < 0.05 and abs(mx[-1, 320] - 320 + expect) < 0.05
    assert abs(mx[240, 320] - 320) < 0.05 and np.abs(my[:, 320] - np.arange(480)).max() < 0.05
    # the same point seen from the turned camera: the first row's ray at x turns by 0.9 degrees about y to a z of
    # cos(0.9 deg) - x sin(0.9 deg), which divides its depth (x = -0.64 at the left edge: 1 % less)
    x = (0 - 319.5) / 500.0
    turned_z = np.cos(np.radians(0.9)) - x * np.sin(np.radians(0.9))
    assert abs(z_factor[0, 0] - 1.0 / turned_z) < 1e-4 and abs(z_factor[240, 320] - 1.0) < 1e-5


def test_the_turn_is_measured_from_the_frames_beside():
    """Two views 2 frames apart: on the ``turns`` path (4 mm a frame) the rotation from corners, with and without
    depth, is within 3 % of the path's; on the smooth path, which travels 3 cm a frame, the parallax is read as a
    turn (half the rotation again) unless the depth keeps it out (within 20 %)."""
    cam, scene = default_intrinsics(160, 120), make_scene(0)
    for motion, tol_depth, tol_turn_only in (("turns", 0.03, 0.03), ("smooth", 0.2, None)):
        path = camera_path(20, 0, motion)
        ref = _turn(path, 10)
        (rgb_a, depth_a), (rgb_b, _) = (render_view(scene, cam, path[j]) for j in (9, 11))
        grey = [np.round(x.mean(2) * 255).astype(np.uint8) for x in (rgb_a, rgb_b)]
        with_depth = measure_angular_velocity(*grey, cam, None, 2 / FPS, depth_a=depth_a)
        turn_only = measure_angular_velocity(*grey, cam, None, 2 / FPS)
        err_depth, err_turn = (np.linalg.norm(w - ref) / np.linalg.norm(ref) for w in (with_depth, turn_only))
        assert err_depth < tol_depth, (motion, with_depth, ref)
        if tol_turn_only is not None:
            assert err_turn < tol_turn_only, (motion, turn_only, ref)
        else:
            assert err_turn > 0.4, (motion, turn_only, ref)
    flat = np.full((120, 160), 128, np.uint8)
    assert measure_angular_velocity(flat, flat, cam, None, 2 / FPS) is None  # no corner: no estimate


def test_a_source_rectifies_its_frames_and_a_run_reopens_it_so(turning):
    src = open_source(turning / "rs", rolling_shutter=READOUT, resolution=(80, 60))
    assert src.readout == READOUT
    w = src.angular_velocity(src.source_index(3))
    assert np.linalg.norm(w - _turn(camera_path(6, 2, "turns"), 3)) < 0.1 * np.linalg.norm(w)
    gs = open_source(turning / "gs", resolution=(80, 60))[3].rgb
    raw = open_source(turning / "rs", resolution=(80, 60))[3].rgb
    fixed = src[3].rgb
    edge = (slice(2, 12), slice(6, -6))  # the top rows, away from the border the rectification fills in
    assert np.abs(fixed[edge] - gs[edge]).mean() < 0.5 * np.abs(raw[edge] - gs[edge]).mean()
    again = reopen_source(json.loads(json.dumps(source_spec(src))))
    assert again.readout == READOUT and np.array_equal(again[3].rgb, fixed)
    assert reopen_source(source_spec(open_source(turning / "rs"))).readout == 0.0
    assert src[3].turn_rate == pytest.approx(np.degrees(np.linalg.norm(w)))
    assert open_source(turning / "rs")[3].turn_rate is None


def test_a_run_says_what_it_rectified(turning, tmp_path):
    """frames.csv carries each frame's measured turn rate, run.json the readout, and --resume reopens the same."""
    from rrto_slam.pipeline import read_frames_csv

    out = tmp_path / "run"
    assert main(["track", str(turning / "rs"), "--rolling-shutter", str(READOUT), "--max-frames", "3",
                 "--resolution", "80x60", "--config", "fast", "--variant", "photometric", "--out", str(out),
                 "--no-progress"]) == 0
    rows = read_frames_csv(out / "frames.csv")
    rates = [float(r["turn_rate_deg_s"]) for r in rows]
    path = camera_path(6, 2, "turns")
    for k, rate in zip(range(1, 3), rates[1:]):
        assert rate == pytest.approx(np.degrees(np.linalg.norm(_turn(path, k))), rel=0.1)
    assert json.loads((out / "run.json").read_text())["source"]["rolling_shutter"] == READOUT


def test_a_video_is_read_forwards_once(turning, tmp_path, monkeypatch):
    """The frames beside each one are read in order (a video decodes forwards; at stride 1 each frame once)."""
    from rrto_slam.data.sources import VideoSource

    write_sequence(tmp_path / "v", frames=5, width=64, height=48, seed=2, motion="turns", rolling_shutter=READOUT)
    loads = []
    original = VideoSource._load
    monkeypatch.setattr(VideoSource, "_load", lambda self, i: loads.append(i) or original(self, i))
    src = open_source(tmp_path / "v" / "video.mp4", rolling_shutter=READOUT)
    loads.clear()
    frames = [f.rgb for f in src]
    assert len(frames) == 5 and loads == sorted(loads) and len(loads) == len(set(loads)) == 5


@pytest.mark.parametrize("bad", ["-0.01", "30", "nan"])
def test_a_readout_out_of_range_is_refused(turning, bad, capsys):
    with pytest.raises(InputError, match="seconds"):
        open_source(turning / "rs", rolling_shutter=float(bad))
    assert main(["info", str(turning / "rs"), "--rolling-shutter", bad]) != 0
    assert "seconds" in capsys.readouterr().err


@pytest.mark.slow
def test_tracking_a_rolling_shutter_rectified_matches_the_global_shutter(tmp_path):
    """``synth --motion turns --rolling-shutter`` tracked with the rectification turns almost as accurately as the
    same scene and path seen through a global shutter (RPE_r 0.030 against 0.024 degrees, at the fast preset's
    iterations and fewer in the local model and the map's replay); tracked as recorded, the turn during each readout
    costs 3.3 times the error (0.099). (The ATE of a 3 cm path after a Sim(3) alignment
    says little here.)"""
    from rrto_slam.config import load_config
    from rrto_slam.evaluation import evaluate_frames
    from rrto_slam.pipeline import track_sequence

    for name, readout in (("gs", 0.0), ("rs", READOUT)):
        write_sequence(tmp_path / name, frames=10, width=160, height=120, seed=0, motion="turns", video=False,
                       rolling_shutter=readout)
    cfg = load_config("fast", ["local.max_iters=3", "mapping.replay_iters=1"], variant="rrto")
    scores = {}
    for name, folder, readout in (("global", "gs", 0.0), ("rectified", "rs", READOUT), ("as recorded", "rs", 0.0)):
        res = track_sequence(open_source(tmp_path / folder, rolling_shutter=readout), cfg, None, progress=False)
        m = evaluate_frames(res.poses_c2w, res.gt_c2w)
        scores[name] = m["rpe_rot_rmse_deg"]
    assert scores["rectified"] < 1.75 * scores["global"], scores
    assert scores["as recorded"] > 2.5 * scores["rectified"], scores


def test_the_benchmark_kinect_folders_say_how_to_rectify(tmp_path, caplog):
    import logging

    from rrto_slam.pipeline import _hint_rolling_shutter

    folder = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_sequence(folder, frames=2, width=64, height=48, seed=0, video=False)
    with caplog.at_level(logging.INFO, logger="rrto_slam"):
        _hint_rolling_shutter(open_source(folder))
        assert "--rolling-shutter 0.025" in caplog.text
        caplog.clear()
        _hint_rolling_shutter(open_source(folder, rolling_shutter=0.025))  # rectified: nothing to say
        plain = tmp_path / "plain"
        write_sequence(plain, frames=2, width=64, height=48, seed=0, video=False)
        _hint_rolling_shutter(open_source(plain))
        assert "rolling" not in caplog.text


def test_the_frames_beside_are_checked_before_a_run(tmp_path):
    """A rolling-shutter source reads the native frames beside each selected one: a missing one is refused before
    the run starts, naming the file; the same frames without the rectification need only the selected ones."""
    write_sequence(tmp_path / "s", frames=5, width=64, height=48, seed=0, video=False)
    (tmp_path / "s" / "rgb" / "000001.png").unlink()  # skipped at --stride 2, beside frames 0 and 2
    open_source(tmp_path / "s", stride=2).check_frames()
    with pytest.raises(InputError, match="000001.png"):
        open_source(tmp_path / "s", stride=2, rolling_shutter=READOUT).check_frames()
