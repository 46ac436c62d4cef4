"""Global bundle adjustment over feature tracks (rrto_slam.backend.bundle): it removes a scale drift."""

import numpy as np
import pytest

from rrto_slam.backend.bundle import bundle_adjust, camera_mode
from rrto_slam.config import BundleConfig
from rrto_slam.data import open_source
from rrto_slam.evaluation import ate_rmse, path_length
from rrto_slam.synthetic import write_sequence


@pytest.fixture(scope="module")
def fast_pass(tmp_path_factory):
    """12 frames at 240x180 of a path covered twice as fast as the default (6 cm per frame)."""
    seq = tmp_path_factory.mktemp("bundle") / "seq"
    write_sequence(seq, frames=12, width=240, height=180, seed=0, speed=2, video=False)
    src = open_source(seq)
    return src, [f.rgb for f in src], np.stack([f.pose_c2w for f in src])


def drifted(ref: np.ndarray, shrink: float, noise: float, seed: int = 0) -> np.ndarray:
    """Each step of ``ref`` shorter by ``shrink`` per frame (a monocular tracker's scale sliding), plus noise."""
    rng = np.random.default_rng(seed)
    est = ref.copy()
    for k in range(1, len(ref)):
        step = ref[k, :3, 3] - ref[k - 1, :3, 3]
        est[k, :3, 3] = est[k - 1, :3, 3] + step * (1 - shrink * k) + rng.normal(0, noise, 3)
    return est


def test_bundle_adjustment_removes_a_scale_drift(fast_pass):
    src, images, ref = fast_pass
    est = drifted(ref, shrink=0.04, noise=0.002)  # the last step is 44 % short
    before = ate_rmse(est, ref)
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig())
    assert res is not None and res.tracks > 200 and res.rmse_px_after < 0.5 < res.rmse_px_before
    after = np.stack([np.linalg.inv(p) for p in res.poses])
    assert ate_rmse(after, ref) < 0.1 * before
    assert np.allclose(after[0], est[0], atol=1e-6)  # the gauge: the first pose stays
    # the scale of the output is the tracked one (first pose to the farthest), and the drift is gone from it
    steps = np.linalg.norm(np.diff(after[:, :3, 3], axis=0), axis=1)
    ref_steps = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    ratio = steps / ref_steps
    assert ratio[:4].mean() == pytest.approx(ratio[-4:].mean(), rel=0.05)


def test_the_solves_before_the_retriangulation_take_a_spread_of_the_tracks(fast_pass, monkeypatch):
    """``bundle.first_tracks`` caps the solves from the tracked start (the slow ones) to tracks spread over the
    sequence; every track comes back at the re-triangulation, and the drift is removed as with all of them."""
    import rrto_slam.backend.bundle as bundle

    src, images, ref = fast_pass
    est = drifted(ref, shrink=0.04, noise=0.002)
    solved = []
    real = bundle.solve_rounds
    monkeypatch.setattr(bundle, "solve_rounds", lambda kept, *a: solved.append(kept) or real(kept, *a))
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig(first_tracks=60))
    first, last = solved
    assert len(first) == 60 < len(last)
    frames = {f for obs, _, _ in first for f, _ in obs}
    assert frames == set(range(len(ref)))  # spread: every frame keeps tracks
    assert ate_rmse(np.stack([np.linalg.inv(p) for p in res.poses]), ref) < 0.1 * ate_rmse(est, ref)


def test_bundle_adjustment_leaves_an_exact_trajectory_alone(fast_pass):
    src, images, ref = fast_pass
    res = bundle_adjust(images, [np.linalg.inv(p) for p in ref], src.intrinsics, [1.0] * (len(ref) - 1),
                        BundleConfig())
    after = np.stack([np.linalg.inv(p) for p in res.poses])
    # features at 240x180 on a band-limited texture: 2 mm of the 0.66 m path, where the drift test starts at 3 cm
    assert ate_rmse(after, ref, "none") < 0.005 * path_length(ref)
    assert np.allclose(res.depth_scales, 1.0, atol=0.01)


def test_a_guessed_focal_length_is_refined_and_a_given_one_held(fast_pass):
    """With ``bundle.intrinsics`` null the solve refines a field-of-view guess's focal length (here 15 % off) and
    holds a given camera as it is; the refined camera is the true one to a few per cent, and so is the trajectory."""
    import dataclasses

    src, images, ref = fast_pass
    images, ref = images[:8], ref[:8]  # enough to fix the focal length
    true = src.intrinsics
    guess = dataclasses.replace(true, fx=1.15 * true.fx, fy=1.15 * true.fy)
    est = [np.linalg.inv(p) for p in drifted(ref, shrink=0.02, noise=0.002)]
    conf = [0.9] * (len(ref) - 1)
    cfg = BundleConfig()
    refined = bundle_adjust(images, est, guess, conf, cfg, camera_guessed=True)
    held = bundle_adjust(images, est, guess, conf, cfg, camera_guessed=False)
    assert refined.intrinsics == "focal" and held.intrinsics == "fixed" and held.camera["fx"] == guess.fx
    assert refined.camera["fx"] == pytest.approx(true.fx, rel=0.03)
    ate = {name: ate_rmse(np.stack([np.linalg.inv(p) for p in res.poses]), ref) for name, res in
           (("refined", refined), ("held", held))}
    # the wrong focal length held costs accuracy (measured: 0.70 mm refined, 0.98 mm held; with the front end
    # before RootSIFT, mutual matches and the long pairs the held one was twice as far off)
    assert ate["refined"] < ate["held"]
    # a setting decides over the guess
    assert camera_mode(BundleConfig(intrinsics="fixed"), True) == "fixed"
    assert camera_mode(BundleConfig(intrinsics="focal"), False) == "focal"


def test_a_guessed_camera_stays_a_guess_when_the_run_is_reopened(synth_smooth, tmp_path, caplog):
    """A bare video's field-of-view guess is recorded in the run's source description, so a resumed run's (or
    ``tools/bench_monocular.py bundle``'s) adjustment refines it as the first run's did; a given camera is not."""
    import json
    import shutil

    from rrto_slam.run_folder import reopen_source, source_spec

    bare = tmp_path / "bare.mp4"
    shutil.copy(synth_smooth / "video.mp4", bare)  # without the intrinsics file beside the original
    guessed = open_source(bare)
    assert guessed.intrinsics_guessed and "guessing a 79 degree" in caplog.text
    spec = json.loads(json.dumps(source_spec(guessed)))
    assert spec["intrinsics_guessed"] and reopen_source(spec).intrinsics_guessed
    given = source_spec(open_source(synth_smooth / "video.mp4"))
    assert "intrinsics_guessed" not in given and not reopen_source(given).intrinsics_guessed


def test_the_variant_decides_unless_the_setting_does(synth_smooth):
    """rrto-graph adjusts monocular runs, the paper's variants do not (photometric stays CF-3DGS), sensor depth
    never; ``bundle.enabled`` forces it either way."""
    from rrto_slam.config import load_config
    from rrto_slam.pipeline import Tracker

    src = open_source(synth_smooth / "video.mp4")

    def applies(variant, depth, overrides=()):
        cfg = load_config("default", list(overrides), variant=variant)
        tracker = Tracker(src.intrinsics, cfg, len(src), depth=depth)
        return tracker.bundle_adjust(src) is not None  # nothing tracked: where it applies it says applied: false

    assert applies("rrto-graph", "geometric") and not applies("photometric", "geometric")
    assert not applies("rrto-graph", "sensor")
    assert applies("photometric", "geometric", ["bundle.enabled=true"])
    assert not applies("rrto-graph", "geometric", ["bundle.enabled=false"])


def test_too_few_tracks_leave_the_poses_as_tracked(fast_pass):
    src, images, ref = fast_pass
    flat = [np.full_like(images[0], 0.5)] * len(images)  # no texture: no features
    assert bundle_adjust(flat, [np.linalg.inv(p) for p in ref], src.intrinsics, [1.0] * (len(ref) - 1),
                         BundleConfig()) is None
    with pytest.raises(ValueError, match="images for"):
        bundle_adjust(images[:-1], [np.linalg.inv(p) for p in ref], src.intrinsics, [1.0] * (len(ref) - 1),
                      BundleConfig())


def test_a_monocular_run_with_the_stage_on_is_adjusted_at_native_size(tmp_path):
    """`track video.mp4 --set bundle.enabled=true`: run.json says what the stage did, at the video's own size."""
    import json

    from rrto_slam.cli import main
    from rrto_slam.file_interface import read_tum_trajectory

    seq = tmp_path / "seq"
    write_sequence(seq, frames=10, width=160, height=120, seed=0, speed=2)
    run = tmp_path / "run"
    assert main(["track", str(seq / "video.mp4"), "--out", str(run), "--no-progress", "--resolution", "80x60",
                 "--variant", "photometric", "--set", "bundle.enabled=true"]) == 0
    doc = json.loads((run / "run.json").read_text())
    assert doc["bundle"]["applied"] and doc["bundle"]["size"] == [160, 120] and doc["bundle"]["tracks"] > 50
    assert doc["bundle"]["rmse_px_after"] < doc["bundle"]["rmse_px_before"]
    assert doc["stage_seconds"]["bundle"] > 0
    _, est = read_tum_trajectory(run / "trajectory.txt")
    _, ref = read_tum_trajectory(seq / "groundtruth.txt")
    # tracked at 80x60 alone: 0.029 m (7.1 % of the 0.41 m path)
    assert ate_rmse(est, ref) < 0.03 * path_length(ref)


def test_a_run_stopped_in_the_stage_keeps_its_tracked_poses_and_resumes_there(tmp_path, monkeypatch):
    """SIGTERM (or Ctrl-C) while the bundle adjustment runs: the stage stops at its next step, the tracked poses are
    written unadjusted, run.json says ``interrupted``, and ``--resume`` runs only the stage."""
    import json
    import signal

    import rrto_slam.backend.bundle as bundle
    from rrto_slam.checkpoint import load_checkpoint
    from rrto_slam.cli import main
    from rrto_slam.file_interface import read_tum_trajectory

    seq = tmp_path / "seq"
    write_sequence(seq, frames=10, width=160, height=120, seed=0, speed=2)
    run = tmp_path / "run"
    match_pair = bundle.match_pair  # the stage's first step (each keyframe's features are found while tracking)

    def terminated_while_matching(*args):
        signal.raise_signal(signal.SIGTERM)  # recorded; raised at the stage's next stop point (the next pair)
        return match_pair(*args)

    monkeypatch.setattr(bundle, "match_pair", terminated_while_matching)
    argv = ["track", str(seq / "video.mp4"), "--out", str(run), "--no-progress", "--resolution", "80x60",
            "--variant", "photometric", "--set", "bundle.enabled=true"]
    assert main(argv) == 143
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "interrupted" and doc["error"] == "Terminated during the bundle adjustment"
    assert doc["bundle"] == {"applied": False} and doc["frames_tracked"] == 10
    stamps, tracked = read_tum_trajectory(run / "trajectory.txt")
    assert len(stamps) == 10
    assert load_checkpoint(run)["loop"].next_position == 10  # every frame tracked: only the stage is left

    monkeypatch.setattr(bundle, "match_pair", match_pair)
    assert main(["track", "--resume", str(run), "--no-progress"]) == 0
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "complete" and doc["bundle"]["applied"] and doc["resumed_at_position"] == 10
    _, adjusted = read_tum_trajectory(run / "trajectory.txt")
    _, ref = read_tum_trajectory(seq / "groundtruth.txt")
    assert ate_rmse(adjusted, ref) < 0.5 * ate_rmse(tracked, ref)  # the stage ran on the resumed run
    assert not (run / "checkpoint.pt").exists()


def test_a_failing_stage_leaves_the_tracked_run(synth_smooth, monkeypatch, caplog):
    """GTSAM refusing a singular system at the end of a long run must not lose the run."""
    import rrto_slam.backend.rrto as backend
    import rrto_slam.pipeline as pipeline
    from rrto_slam.config import load_config

    def singular(*args, **kwargs):
        raise RuntimeError("Indeterminant linear system detected while working near variable x3")

    monkeypatch.setattr(backend, "bundle_adjust", singular)
    src = open_source(synth_smooth / "video.mp4")
    tracker = pipeline.Tracker(src.intrinsics, load_config("default"), len(src), depth="geometric")
    out = tracker.bundle_adjust(src)
    assert out == {"applied": False, "error": "RuntimeError: Indeterminant linear system detected while working "
                                              "near variable x3"}
    assert "the tracked poses stand" in caplog.text


def test_a_frame_few_tracks_reach_is_chained_not_a_veto(fast_pass):
    """One frame without texture (a lens cap, a white wall) sees no track: the stage still adjusts every other
    frame, and puts that one at its solved neighbour's pose composed with the tracked transition between them."""
    src, images, ref = fast_pass
    images = list(images)
    images[6] = np.full_like(images[6], 0.5)
    est = drifted(ref, shrink=0.04, noise=0.002)
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig())
    assert res is not None and res.chained == [6] and res.summary()["chained"] == [6]
    after = np.stack([np.linalg.inv(p) for p in res.poses])
    assert ate_rmse(np.delete(after, 6, 0), np.delete(ref, 6, 0)) < 0.1 * ate_rmse(est, ref)
    neighbour = after[5] @ np.linalg.inv(est[5]) @ est[6]  # the earlier neighbour on a tie
    assert np.allclose(after[6], neighbour, atol=1e-9)
    # half the frames blank: nothing left to hold the trajectory, so the tracked poses stand
    for k in range(0, len(images), 2):
        images[k] = np.full_like(images[k], 0.5)
    assert bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                         BundleConfig()) is None


def test_track_on_a_video_calls_no_colmap_function(tmp_path, monkeypatch):
    """COLMAP is a baseline and a file format, never a part of ``track``: the default variant on a bare video,
    bundle stage included, touches no attribute of pycolmap (each access would be recorded)."""
    import sys

    import rrto_slam.file_interface as fi
    from rrto_slam.api import track

    touched = []

    class Recorder:
        def __getattr__(self, name):
            touched.append(name)
            raise AssertionError(f"track used pycolmap.{name}")

    monkeypatch.setattr(fi, "pycolmap", Recorder())
    monkeypatch.setitem(sys.modules, "pycolmap", Recorder())
    seq = tmp_path / "seq"
    write_sequence(seq, frames=8, width=160, height=120, seed=0, speed=2)
    res = track(seq / "video.mp4", tmp_path / "run", resolution="80x60", progress=False)
    assert res.summary["bundle"]["applied"] and touched == []


def test_the_batched_triangulation_is_the_per_track_one():
    """:func:`_usable` triangulates the tracks of one length at once; each point is :func:`triangulate`'s for its
    track, and the gates drop what they should: a track seen under no parallax and one behind a camera."""
    import torch

    from rrto_slam.backend.bundle import _usable, triangulate
    from rrto_slam.camera import Intrinsics
    from rrto_slam.geometry import se3_exp

    rng = np.random.default_rng(0)
    cam = Intrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
    poses = [se3_exp(torch.tensor([*rng.normal(0, 0.05, 3), 0.1 * k, 0.0, 0.0], dtype=torch.float64)).numpy()
             for k in range(6)]
    points = rng.uniform([-1, -1, 3], [1, 1, 6], (40, 3))
    keypoints = [np.array([cam.K @ (p[:3, :3] @ x + p[:3, 3]) for x in points]) for p in poses]
    keypoints = [kp[:, :2] / kp[:, 2:] + rng.normal(0, 0.3, (len(points), 2)) for kp in keypoints]
    tracks = [[(f, j) for f in range(int(rng.integers(0, 3)), 6)] for j in range(len(points))]
    far = np.array([0.0, 0.0, 1e7])  # no parallax at all
    keypoints = [np.vstack([kp, (cam.K @ (p[:3, :3] @ far + p[:3, 3]))[:2] / (p[:3, :3] @ far + p[:3, 3])[2]])
                 for kp, p in zip(keypoints, poses)]
    tracks.append([(f, len(points)) for f in range(6)])
    lens = np.array([cam.fx, cam.fy, cam.cx, cam.cy, 0.0, 0.0])
    kept = _usable(tracks, keypoints, poses, lens, BundleConfig())
    assert [obs for obs, _, _ in kept] == tracks[:-1]  # all but the one without parallax
    for obs, uv, x in kept:
        ref = triangulate(uv, [poses[f] for f, _ in obs], lens)
        assert np.allclose(x, ref, rtol=1e-9, atol=1e-9)
        assert np.linalg.norm(x - points[obs[0][1]]) < 0.1 * points[obs[0][1]][2]  # 0.3 px noise, short baseline
