"""Feature landmarks online in the fixed-lag smoother (rrto_slam/backend/landmarks.py)."""

import numpy as np
import pytest
import torch
from conftest import through_checkpoint, track_frames

from rrto_slam.backend.factor_graph import NoiseConfig, PoseSmoother
from rrto_slam.camera import Intrinsics
from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.geometry import se3_exp
from rrto_slam.pipeline import Tracker
from rrto_slam.synthetic import write_sequence

CAM = Intrinsics(200.0, 200.0, 160.0, 120.0, 320, 240)
LENS = [CAM.fx, CAM.fy, CAM.cx, CAM.cy]


def _scene(n_poses: int, n_points: int, seed: int = 0):
    """World-to-camera poses walking along x, and points 3-6 units in front of them, with their exact pixels."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n_poses):
        p = np.eye(4)
        p[:3, 3] = [-0.1 * k, 0.0, 0.0]
        poses.append(p)
    points = np.c_[rng.uniform(-2, 2, n_points), rng.uniform(-1.5, 1.5, n_points), rng.uniform(3, 6, n_points)]
    uv = {}
    for k, p in enumerate(poses):
        cam = points @ p[:3, :3].T + p[:3, 3]
        uv[k] = np.c_[CAM.fx * cam[:, 0] / cam[:, 2] + CAM.cx, CAM.fy * cam[:, 1] / cam[:, 2] + CAM.cy]
    return poses, points, uv


def test_landmarks_hold_the_poses_the_between_factors_leave_loose_and_replay_exactly():
    """Five poses whose between factors are deliberately weak (c_k below the insertion threshold), started 2 cm
    off: projection factors of 40 landmarks bring them back to within a millimetre of the truth (the first pose's
    prior fixes the gauge, the weak chain the scale); the stored smoother replays to the same estimate, and the
    solve returns poses only."""
    poses, points, uv = _scene(5, 40)
    rng = np.random.default_rng(1)
    sm = PoseSmoother(lag=10.0, noise=NoiseConfig())
    sm.add_first(0, poses[0])
    off = {}
    for k in range(1, 5):
        delta = poses[k] @ np.linalg.inv(poses[k - 1])
        off[k] = se3_exp(torch.from_numpy(np.r_[rng.normal(0, 0.005, 3), rng.normal(0, 0.02, 3)])).numpy() @ poses[k]
        sm.add_transition(k - 1, k, delta, 0.1, off[k])  # weak: c below the 0.5 threshold
    for j, x in enumerate(points):
        noisy = x + rng.normal(0, 0.1, 3)
        sm.add_landmark(j, noisy, [(k, uv[k][j]) for k in range(3)], LENS, 1.0, 2.0)
    for j in range(len(points)):
        for k in (3, 4):
            assert sm.holds_landmark(j)
            sm.add_observation(j, k, uv[k][j], LENS, 1.0, 2.0)
    solved = sm.solve()
    assert sorted(solved) == [0, 1, 2, 3, 4] and sm.landmarks == 40
    err = max(np.abs(solved[k][:3, 3] - poses[k][:3, 3]).max() for k in range(5))
    start = max(np.abs(off[k][:3, 3] - poses[k][:3, 3]).max() for k in range(1, 5))
    assert err < 1e-3 < start
    assert max(np.linalg.norm(x - points[j]) for j, x in sm.landmark_positions().items()) < 1e-2
    clone = PoseSmoother.__new__(PoseSmoother)
    clone.__setstate__(sm.__getstate__())
    again = clone.smoother.calculateEstimate()
    np.testing.assert_array_equal(np.linalg.inv(again.atPose3(sm_key(4)).matrix()), solved[4])


def sm_key(k):
    from rrto_slam.backend.factor_graph import key

    return key(k)


def test_a_landmark_leaves_with_the_first_pose_that_saw_it():
    """Marginalised with its first observation's pose: the smoother no longer holds it, and says so."""
    poses, points, uv = _scene(8, 12)
    sm = PoseSmoother(lag=2.0)
    sm.add_first(0, poses[0])
    sm.add_transition(0, 1, poses[1] @ np.linalg.inv(poses[0]), 1.0, poses[1])
    for j, x in enumerate(points):
        sm.add_landmark(j, x, [(0, uv[0][j]), (1, uv[1][j])], LENS, 1.0, 2.0)
    sm.solve()
    assert sm.holds_landmark(0) and len(sm.landmark_positions()) == 12
    for k in range(2, 5):
        sm.add_transition(k - 1, k, poses[k] @ np.linalg.inv(poses[k - 1]), 1.0, poses[k])
        sm.solve()
    assert not sm.holds_landmark(0) and sm.landmark_positions() == {}


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    out = tmp_path_factory.mktemp("landmarks")
    write_sequence(out, frames=9, width=320, height=240, seed=0, speed=3)
    return out / "video.mp4"


# 2 degrees of parallax: this short video's baselines give the default 5 no landmark to start
SETTINGS = ["landmarks.enabled=true", "landmarks.min_parallax_deg=2", "bundle.enabled=false",
            "mapping.replay_iters=2", "local.max_iters=5", "overlap_stages=false"]


def test_a_monocular_run_adds_landmarks_its_memory_bounded_and_resumes_as_the_uninterrupted_one(video, tmp_path):
    """On a video the keyframes' features become landmarks (frames.csv counts them), the front end keeps only the
    recent keyframes, and a run checkpointed part-way and resumed ends with the uninterrupted run's poses."""
    src = open_source(video, resolution=(80, 60))
    cfg = load_config("fast", SETTINGS)
    torch.manual_seed(0)
    np.random.seed(0)
    whole = Tracker(src.intrinsics, cfg, n_frames=len(src), depth="geometric")
    assert whole.use_features(src)
    track_frames(whole, src, 0, len(src))
    front = whole.landmark_front
    assert front.camera.width == 320  # the features' own size, not the tracker's
    new = [r.landmarks_new for r in whole.records]
    assert sum(new) == whole.smoother.landmarks > 50 and sum(r.landmarks_seen for r in whole.records) > 50
    lag = cfg.window.size - 1
    assert len(front.recent) <= cfg.landmarks.span and len(front.pixels) <= lag + 1
    assert min(max(obs) for obs in front.tracks.values()) >= len(src) - 1 - lag
    result = whole.result()

    torch.manual_seed(0)
    np.random.seed(0)
    part = Tracker(src.intrinsics, cfg, n_frames=len(src), depth="geometric")
    part.use_features(src)
    track_frames(part, src, 0, 5)
    resumed = through_checkpoint(part, src, 5, tmp_path)
    assert resumed.use_features(src) and resumed.landmark_front.next_track == part.landmark_front.next_track
    again = track_frames(resumed, src, 5, len(src)).result()
    assert np.abs(again.poses_c2w - result.poses_c2w).max() <= 1e-9


def test_keyframe_features_are_found_where_landmarks_or_the_bundle_adjustment_use_them(video):
    """Monocular rrto-graph: landmarks and features; landmarks off: features for the bundle adjustment alone; both
    off, or a depth sensor, or a variant without the factor graph and its bundle adjustment: none."""
    src = open_source(video, resolution=(80, 60))

    def found(overrides, depth="geometric", variant=None):
        tracker = Tracker(src.intrinsics, load_config("fast", overrides, variant=variant), depth=depth)
        return tracker.use_features(src), tracker.landmark_front is not None, tracker.backend.keep_features

    assert found([]) == (True, True, True)
    assert found(["landmarks.enabled=false"]) == (True, False, True)
    assert found(["landmarks.enabled=false", "bundle.enabled=false"]) == (False, False, False)
    assert found([], depth="sensor") == (False, False, False)
    assert found([], variant="rrto") == (False, False, False)
