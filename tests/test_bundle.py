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


@pytest.mark.parametrize("features", ["colmap", "opencv"])
def test_bundle_adjustment_removes_a_scale_drift(fast_pass, features):
    src, images, ref = fast_pass
    est = drifted(ref, shrink=0.04, noise=0.002)  # the last step is 44 % short
    before = ate_rmse(est, ref)
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig(features=features))
    assert res is not None and res.tracks > 200 and res.rmse_px_after < 0.5 < res.rmse_px_before
    after = np.stack([np.linalg.inv(p) for p in res.poses])
    assert ate_rmse(after, ref) < 0.1 * before
    assert np.allclose(after[0], est[0], atol=1e-6)  # the gauge: the first pose stays
    # the scale of the output is the tracked one (first pose to the farthest), and the drift is gone from it
    steps = np.linalg.norm(np.diff(after[:, :3, 3], axis=0), axis=1)
    ref_steps = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    ratio = steps / ref_steps
    assert ratio[:4].mean() == pytest.approx(ratio[-4:].mean(), rel=0.05)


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
    cfg = BundleConfig(features="opencv")  # the quicker front end: the camera's handling is the same for both
    refined = bundle_adjust(images, est, guess, conf, cfg, camera_guessed=True)
    held = bundle_adjust(images, est, guess, conf, cfg, camera_guessed=False)
    assert refined.intrinsics == "focal" and held.intrinsics == "fixed" and held.camera["fx"] == guess.fx
    assert refined.camera["fx"] == pytest.approx(true.fx, rel=0.03)
    ate = {name: ate_rmse(np.stack([np.linalg.inv(p) for p in res.poses]), ref) for name, res in
           (("refined", refined), ("held", held))}
    assert ate["refined"] < 0.5 * ate["held"]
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
    # tracked at 80x60 alone: 0.029 m (7.1 % of the 0.41 m path); adjusted over COLMAP's 160x120 features 0.0086 m
    # (2.1 %; OpenCV's front end: 0.0035 m)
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
    detect = bundle.detect

    def terminated_while_detecting(images, cfg):
        signal.raise_signal(signal.SIGTERM)  # recorded; raised at the stage's next stop point (the next image)
        return detect(images, cfg)

    monkeypatch.setattr(bundle, "detect", terminated_while_detecting)
    argv = ["track", str(seq / "video.mp4"), "--out", str(run), "--no-progress", "--resolution", "80x60",
            "--variant", "photometric", "--set", "bundle.enabled=true", "--set", "bundle.features=opencv"]
    assert main(argv) == 143
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "interrupted" and doc["error"] == "Terminated during the bundle adjustment"
    assert doc["bundle"] == {"applied": False} and doc["frames_tracked"] == 10
    stamps, tracked = read_tum_trajectory(run / "trajectory.txt")
    assert len(stamps) == 10
    assert load_checkpoint(run)["loop"].next_position == 10  # every frame tracked: only the stage is left

    monkeypatch.setattr(bundle, "detect", detect)
    assert main(["track", "--resume", str(run), "--no-progress"]) == 0
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "complete" and doc["bundle"]["applied"] and doc["resumed_at_position"] == 10
    _, adjusted = read_tum_trajectory(run / "trajectory.txt")
    _, ref = read_tum_trajectory(seq / "groundtruth.txt")
    assert ate_rmse(adjusted, ref) < 0.5 * ate_rmse(tracked, ref)  # the stage ran on the resumed run
    assert not (run / "checkpoint.pt").exists()


def test_a_failing_stage_leaves_the_tracked_run(synth_smooth, monkeypatch, caplog):
    """GTSAM refusing a singular system (or COLMAP failing) at the end of a long run must not lose the run."""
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


@pytest.fixture(scope="module")
def faster_pass(tmp_path_factory):
    """12 frames at 240x180 covering the path four times as fast as the default: baseline enough for COLMAP's
    incremental mapping to start (it creates no model from ``fast_pass``)."""
    seq = tmp_path_factory.mktemp("bundle4") / "seq"
    write_sequence(seq, frames=12, width=240, height=180, seed=0, speed=4, video=False)
    src = open_source(seq)
    return src, [f.rgb for f in src], np.stack([f.pose_c2w for f in src])


def test_a_start_far_off_gives_way_to_colmaps_reconstruction(faster_pass):
    """Tracked poses turned by up to 12 degrees and drifting: the solve from them settles far from the reference,
    the one from COLMAP's incremental reconstruction over the same matches does not, and explains more of the
    observations, so it is kept; its output is still in the tracked poses' gauge (the first pose where it was)."""
    from scipy.spatial.transform import Rotation

    src, images, ref = faster_pass
    rng = np.random.default_rng(1)
    est = drifted(ref, shrink=0.04, noise=0.01)
    turns = Rotation.from_rotvec(np.cumsum(rng.normal(0, np.radians(2.5), (len(ref), 3)), axis=0)).as_matrix()
    turns[0] = np.eye(3)
    est[:, :3, :3] = turns @ est[:, :3, :3]
    w2c, conf = [np.linalg.inv(p) for p in est], [0.9] * (len(ref) - 1)
    alone = bundle_adjust(images, w2c, src.intrinsics, conf, BundleConfig(colmap_start_below=0.0))
    both = bundle_adjust(images, w2c, src.intrinsics, conf, BundleConfig())
    # from the tracked poses alone the solve is refused (too few tracks triangulate at them: the poses stand) or
    # lands off, explaining little; either way far from where COLMAP's start, tried for that reason, leads
    alone_poses = est if alone is None else np.stack([np.linalg.inv(p) for p in alone.poses])
    assert alone is None or (alone.start == "tracked" and alone.starts.keys() == {"tracked"})
    assert both.start == "colmap" and both.starts["colmap"] > (both.starts["tracked"] or 0)
    after = np.stack([np.linalg.inv(p) for p in both.poses])
    assert ate_rmse(after, ref) < 0.005 * path_length(ref) < 0.2 * ate_rmse(alone_poses, ref)
    assert np.allclose(after[0], est[0], atol=1e-6)


def test_where_both_starts_agree_the_tracked_one_is_kept(faster_pass):
    """Turned by a degree a frame, the tracked poses lead the solve to the solution COLMAP's start reaches: the same
    observations, and the tie goes to the tracked start; a solution that explains this much is not second-guessed
    by default."""
    from scipy.spatial.transform import Rotation

    src, images, ref = faster_pass
    rng = np.random.default_rng(1)
    est = drifted(ref, shrink=0.04, noise=0.01)
    est[1:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, np.radians(1.0), (len(ref) - 1, 3)),
                                                     axis=0)).as_matrix() @ est[1:, :3, :3]
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig(colmap_start_below=1.0))  # COLMAP's start tried whatever the tracked one gives
    assert res.start == "tracked" and res.starts["tracked"] == res.starts["colmap"] == res.observations
    assert res.observations >= 0.85 * res.observed  # so by default the second start is not tried at all
    default = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                            BundleConfig())
    assert default.starts.keys() == {"tracked"}
    # the same solution as the tracked start's above, up to COLMAP's matching, which moves a few of the ~15000
    # observations from one run to the next (its threads)
    centres = [np.stack([np.linalg.inv(p)[:3, 3] for p in r.poses]) for r in (default, res)]
    assert np.abs(centres[0] - centres[1]).max() < 1e-4 * path_length(ref)
    assert ate_rmse(np.stack([np.linalg.inv(p) for p in res.poses]), ref) < 0.005 * path_length(ref)


def test_colmaps_reconstruction_failing_leaves_the_tracked_solution(faster_pass, monkeypatch):
    """COLMAP's mapping raising (its own errors come as RuntimeError) costs the second start, not the first's
    solution, which is kept with a warning."""
    import rrto_slam.backend.bundle as B

    src, images, ref = faster_pass

    def broken(*args):
        raise RuntimeError("no initial pair")

    monkeypatch.setattr(B, "colmap_start", broken)
    est = drifted(ref, shrink=0.04, noise=0.002)
    res = bundle_adjust(images, [np.linalg.inv(p) for p in est], src.intrinsics, [0.9] * (len(ref) - 1),
                        BundleConfig(colmap_start_below=1.0))
    assert res is not None and res.start == "tracked" and res.starts == {"tracked": res.observations, "colmap": None}
    assert ate_rmse(np.stack([np.linalg.inv(p) for p in res.poses]), ref) < 0.005 * path_length(ref)
