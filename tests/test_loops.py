"""Loop closure over a global keyframe pose graph (rrto_slam/backend/loops.py)."""

import numpy as np
import pytest
import torch
from conftest import relative, track_frames

from rrto_slam.backend.factor_graph import NoiseConfig, PoseSmoother
from rrto_slam.backend.loops import LoopCloser, thumbnail
from rrto_slam.checkpoint import LoopState, load_checkpoint, restore_random_state, save_checkpoint
from rrto_slam.config import LoopConfig, load_config
from rrto_slam.data import open_source
from rrto_slam.geometry import rotation_angle, se3_exp
from rrto_slam.pipeline import Tracker
from rrto_slam.synthetic import make_scene, write_sequence

SIZE = dict(width=64, height=48)
# loop closure on, with the fast preset: the mechanism, not the accuracy
FAST = ["loops.enabled=true", "local.max_iters=3", "mapping.replay_iters=1"]
SPEED = 5  # the loop motion's 209 frames a lap in 42
LOOP_FRAMES = 48  # 1.15 laps: frames 42 on see frames 0 on again
CHECKPOINT_AT = 44  # after the first loop edges (frames 42, 43)


def _circle(n: int, drift_deg: float = 0.0) -> list[np.ndarray]:
    """World-to-camera poses around a closed circle of n steps (the last step returns to the start), each tracked
    step turned by ``drift_deg`` too much (the odometry's drift)."""
    poses, truth = [np.eye(4)], [np.eye(4)]
    step = np.eye(4)
    step[:3, :3] = se3_exp(torch.tensor([0.0, 2 * np.pi / n, 0.0, 0.0, 0.0, 0.0])).numpy()[:3, :3]
    step[:3, 3] = [0.3, 0.0, 0.0]
    bias = se3_exp(torch.tensor([0.0, np.radians(drift_deg), 0.0, 0.0, 0.0, 0.0])).numpy()
    for _ in range(n - 1):
        truth.append(step @ truth[-1])
        poses.append(bias @ step @ poses[-1])
    return poses, truth, step


def test_a_loop_edge_closes_the_circle_and_a_false_one_is_dropped():
    """40 poses around a circle whose odometry turns 0.1 degrees a step too far (4 degrees by the end): the loop
    edge from the last pose back to the first brings the end within 2 cm and 0.5 degrees of the truth; a second
    edge that says pose 30 is a metre from where the circle puts it is left far from its measurement by the Cauchy
    kernel and dropped."""
    poses, truth, step = _circle(40, drift_deg=0.1)
    loops = LoopCloser(LoopConfig())
    for k in range(1, 40):
        loops.odometry[k] = (relative(poses[k - 1], poses[k]), 0.9)
    loops.accept(39, 0, step, 0.9, 100)  # the true step from the last pose to the first (Delta_{39->0})
    wrong = relative(truth[10], truth[30]).copy()
    wrong[:3, 3] += [1.0, 0.0, 0.0]
    loops.accept(10, 30, wrong, 0.9, 100)
    solved = loops.solve(dict(enumerate(poses)), NoiseConfig(), 0.5)
    rel_end = relative(solved[0], solved[39]) @ np.linalg.inv(relative(truth[0], truth[39]))
    before = relative(poses[0], poses[39]) @ np.linalg.inv(relative(truth[0], truth[39]))
    assert np.degrees(rotation_angle(before[:3, :3])) > 3.5
    assert np.linalg.norm(rel_end[:3, 3]) < 0.02 and np.degrees(rotation_angle(rel_end[:3, :3])) < 0.5
    assert [(e["from"], e["to"]) for e in loops.edges] == [(39, 0)]
    assert loops.rejected[0]["from"] == 10 and "inconsistent" in loops.rejected[0]["reason"]


def test_the_drift_check_refuses_a_twin_place_and_passes_a_drifted_return():
    """A loop edge that says the camera is where it began, after half a circle (the twin of a mirrored room), asks a
    half turn and is refused; one that corrects 3 cm and 2 degrees after a 12 m path passes; the odometry's own
    sigmas widen the limits, so that after a stretch of failed tracking even a half turn passes."""
    loops = LoopCloser(LoopConfig())
    turned = np.diag([-1.0, 1.0, -1.0, 1.0])
    turned[:3, 3] = [0.0, 0.0, 2.0]
    assert "turn" in loops.drift_allows(np.eye(4), turned, path_m=3.1, median_depth=2.0)
    near = se3_exp(torch.tensor([0.0, np.radians(2.0), 0.0, 0.03, 0.0, 0.0])).numpy()
    assert loops.drift_allows(near, np.eye(4), path_m=12.0, median_depth=2.0) is None
    far = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.5, 0.0, 0.0])).numpy()
    assert "shift" in loops.drift_allows(far, np.eye(4), path_m=1.0, median_depth=2.0)
    # 20 confident odometry edges widen the limits by a few degrees and centimetres: the twin is still refused;
    # four weak edges (tracking failed there) leave the odometry unable to say where the camera is: it passes
    for i in range(1, 21):
        loops.odometry[i] = (np.eye(4), 0.9)
    spread = loops.odometry_spread(0, 20, NoiseConfig(), 0.5)
    assert 0 < spread[0] < np.radians(2.0) and 0 < spread[1] < 0.05
    assert "turn" in loops.drift_allows(np.eye(4), turned, 3.1, 2.0, spread)
    for i in range(10, 14):
        loops.odometry[i] = (np.eye(4), 0.1)
    assert loops.drift_allows(np.eye(4), turned, 3.1, 2.0, loops.odometry_spread(0, 20, NoiseConfig(), 0.5)) is None


def test_a_restarted_smoother_holds_the_moved_poses_its_counts_and_replays():
    """After a loop moved the window: the smoother restarted from the moved poses holds them, keeps its factor
    counts, goes on from them, and a stored copy replays the restart to the same estimate."""
    poses, _, _ = _circle(8)
    sm = PoseSmoother(lag=4.0, noise=NoiseConfig())
    sm.add_first(0, poses[0])
    for k in range(1, 6):
        sm.add_transition(k - 1, k, relative(poses[k - 1], poses[k]), 0.9 if k != 3 else 0.1, poses[k])
    sm.solve()
    counts = (sm.between_factors, sm.weak_factors)
    moved = {k: se3_exp(torch.tensor([0.0, 0.1, 0.0, 0.2, 0.0, 0.0])).numpy() @ poses[k] for k in range(2, 6)}
    sm.restart(moved, {k: 0.9 for k in moved})
    assert (sm.between_factors, sm.weak_factors) == counts
    sm.add_transition(5, 6, relative(poses[5], poses[6]), 0.9, relative(poses[5], poses[6]) @ moved[5])
    out = sm.solve()
    np.testing.assert_allclose(out[5], moved[5], atol=1e-6)
    clone = PoseSmoother.__new__(PoseSmoother)
    clone.__setstate__(sm.__getstate__())
    assert [name for name, _ in clone._calls] == ["restart", "add_transition", "solve"]
    np.testing.assert_array_equal(clone.smoother.calculateEstimate().atPose3(_key(6)).matrix(),
                                  sm.smoother.calculateEstimate().atPose3(_key(6)).matrix())


def _key(k):
    from rrto_slam.backend.factor_graph import key

    return key(k)


def test_a_mirrored_room_looks_the_same_from_the_twin_pose():
    from rrto_slam.synthetic import camera_path, default_intrinsics, render_view

    scene = make_scene(0, texture="mirrored")
    pose = camera_path(5, 0, "loop")[3]
    a, da = render_view(scene, default_intrinsics(40, 30), pose, supersample=1)
    b, db = render_view(scene, default_intrinsics(40, 30), np.diag([-1.0, 1.0, -1.0, 1.0]) @ pose, supersample=1)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(da, db, atol=1e-4)
    assert float(thumbnail(a) @ thumbnail(b)) > 0.999


# -- tracked sequences ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def circled(tmp_path_factory):
    """The ``loop`` motion at 64x48, 1.15 laps, tracked (RGB-D, rrto-graph) up to frame CHECKPOINT_AT, a checkpoint
    written there: (tracker, source, checkpoint folder)."""
    root = tmp_path_factory.mktemp("loops")
    write_sequence(root / "seq", frames=LOOP_FRAMES, speed=SPEED, motion="loop", video=False, **SIZE)
    src = open_source(root / "seq")
    tracker = track_frames(Tracker(src.intrinsics, load_config("fast", FAST), len(src)), src, 0, CHECKPOINT_AT)
    save_checkpoint(root, tracker, LoopState(CHECKPOINT_AT, [], 0.0), src)
    return tracker, src, root


def _error(result, a: int, b: int) -> tuple[float, float]:
    """How far the run puts frame b from frame a against the reference: translation, rotation (degrees)."""
    gt, est = result.gt_c2w, result.poses_c2w
    err = np.linalg.inv(np.linalg.inv(gt[a]) @ gt[b]) @ (np.linalg.inv(est[a]) @ est[b])
    return float(np.linalg.norm(err[:3, 3])), float(np.degrees(rotation_angle(err[:3, :3])))


def _restored(folder, src):
    state = load_checkpoint(folder)
    restore_random_state(state)
    return Tracker.restore(src.intrinsics, state["config"], len(src), state["depth"], state["tracker"])


def test_a_closed_loop_is_found_the_end_meets_the_start_and_a_resume_is_bitwise(circled):
    """Frames 42 on see the first frames again: loop edges are accepted to them, each a true loop (its relative
    pose within 5 cm and 2 degrees of the reference's), the frames that closed the loop end within 2 cm and half a
    degree of where the reference puts them relative to frame 0 (how the pose graph moves a drifted lap is
    test_a_loop_edge_closes_the_circle_and_a_false_one_is_dropped's), and a run
    restored from the checkpoint (written after the smoother's restart) gives the uninterrupted run's trajectory bit
    for bit."""
    tracker, src, folder = circled
    again = _restored(folder, src)
    state = load_checkpoint(folder)
    track_frames(tracker, src, CHECKPOINT_AT, LOOP_FRAMES)
    restore_random_state(state)
    track_frames(again, src, CHECKPOINT_AT, LOOP_FRAMES)
    loops = tracker.loops.summary()
    assert loops["accepted"] >= 3 and all(e["c"] >= 0.8 and e["to"] - e["from"] >= 15 for e in loops["edges"])
    assert all("below" in r["reason"] for r in loops["rejections"])  # a true loop: none refused by the drift check
    result = tracker.result()
    for e in tracker.loops.edges:  # each a true loop: within 5 cm and 2 degrees of the reference's relative pose
        off = e["delta"] @ np.linalg.inv(np.linalg.inv(result.gt_c2w[e["to"]]) @ result.gt_c2w[e["from"]])
        assert np.linalg.norm(off[:3, 3]) < 0.05 and np.degrees(rotation_angle(off[:3, :3])) < 2.0, e
    for k in range(42, LOOP_FRAMES):
        shift, turn = _error(result, 0, k)
        assert shift < 0.02 and turn < 0.5, k
    np.testing.assert_array_equal(again.result().poses_c2w, result.poses_c2w)
    assert again.loops.summary() == loops


def test_a_loop_edge_whose_backward_solve_breaks_gets_a_low_c_and_is_rejected(circled):
    """The backward solves of frame CHECKPOINT_AT broken (their result turned by 25 degrees): its loop candidate's
    cycle does not close, c falls below 0.1 and the edge is refused, not inserted as a weak factor."""
    _, src, folder = circled
    tracker = _restored(folder, src)
    solve = tracker.backend.backward_solver

    def broken(*args, **kwargs):
        res = solve(*args, **kwargs)
        res.delta = se3_exp(torch.tensor([0.0, np.radians(25.0), 0.0, 0.1, 0.0, 0.0])) @ res.delta
        return res

    tracker.backend.backward_solver = broken
    accepted = len(tracker.loops.edges)
    tracker.step(src[CHECKPOINT_AT], CHECKPOINT_AT)
    assert len(tracker.loops.edges) == accepted
    last = tracker.loops.rejected[-1]
    assert last["to"] == len(tracker.records) - 1 and last["c"] < 0.1 and "threshold" in last["reason"]


def test_no_loop_is_accepted_in_a_mirrored_room(tmp_path):
    """Half a lap of the loop motion in the mirrored room: from frame 21 the camera sees the twin of what it saw
    first (the same images and depth, half a turn away). Place recognition and the feature check find the twins;
    the drift check refuses every one, and no loop edge moves the trajectory."""
    write_sequence(tmp_path / "seq", frames=24, speed=SPEED, motion="loop", texture="mirrored", video=False, **SIZE)
    src = open_source(tmp_path / "seq")
    tracker = track_frames(Tracker(src.intrinsics, load_config("fast", FAST), len(src)), src, 0, len(src))
    loops = tracker.loops.summary()
    assert loops["accepted"] == 0
    assert loops["rejected"] >= 1 and all("turn" in r["reason"] for r in loops["rejections"])
