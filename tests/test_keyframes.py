"""Keyframes (``keyframe_every`` N > 1): every N-th tracked frame goes through every stage of the variant; each frame
between is tracked against the last keyframe's local model alone, and its pose follows its keyframe's refinements."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import through_checkpoint, track_frames

from rrto_slam.cli import main
from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.file_interface import read_tum_trajectory
from rrto_slam.geometry import rotation_angle
from rrto_slam.pipeline import Tracker, read_frames_csv

SETTINGS = ["mapping.replay_iters=3", "local.max_iters=30"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from rrto_slam.synthetic import write_sequence

    out = tmp_path_factory.mktemp("keyframes_seq")
    write_sequence(out, frames=10, width=80, height=60, seed=4, motion="smooth")
    return out


def test_frames_between_keyframes_follow_their_keyframe(seq, tmp_path, monkeypatch):
    seen, tracked_at = {}, {}
    import rrto_slam.pipeline as pipeline

    original, step_between = pipeline.Tracker.frames, pipeline.Tracker._step_between

    def frames(self):  # the tracker the run used, to read its records after the run
        seen["tracker"] = self
        return original(self)

    def between(self, *args):  # each between frame's pose when it was tracked
        rec = step_between(self, *args)
        tracked_at[rec.position] = rec.pose.clone()
        return rec

    monkeypatch.setattr(pipeline.Tracker, "frames", frames)
    monkeypatch.setattr(pipeline.Tracker, "_step_between", between)
    run = tmp_path / "run"
    args = ["track", str(seq), "--out", str(run), "--no-progress", "--keyframe-every", "3"]
    assert main(args + sum((["--set", s] for s in SETTINGS), [])) == 0
    tracker = seen["tracker"]
    assert [r.position for r in tracker.records] == [0, 3, 6, 9]
    assert [(r.position, r.anchor) for r in tracker.between] == [(1, 0), (2, 0), (4, 1), (5, 1), (7, 2), (8, 2)]

    src = open_source(seq)
    _, poses = read_tum_trajectory(run / "trajectory.txt")
    assert len(poses) == 10
    moved = 0
    for r in tracker.between:
        key = tracker.records[r.anchor]
        # the written pose is the transition composed with the keyframe's final (refined) pose
        np.testing.assert_allclose(np.linalg.inv(poses[r.position]), (r.delta @ key.pose).numpy(), atol=1e-6)
        moved += not torch.allclose(tracked_at[r.position], r.delta @ key.pose, atol=1e-6)
        # tracked against the keyframe, not against the frame before: the transition is the keyframe's to this frame
        # (one or two steps of 3 cm; measured off by 0.3 to 11 mm at this 80x60 size)
        truth = np.linalg.inv(src[r.position].pose_c2w) @ src[key.position].pose_c2w
        off = np.linalg.inv(truth) @ r.delta.numpy()
        assert np.linalg.norm(off[:3, 3]) < 0.25 * np.linalg.norm(truth[:3, 3])
        assert np.degrees(rotation_angle(off[:3, :3])) < 0.5
    assert moved == 4  # the keyframes after the first (the window's fixed anchor) were refined after their frames

    rows = read_frames_csv(run / "frames.csv")
    assert [r["keyframe"] for r in rows] == ["True" if p % 3 == 0 else "False" for p in range(10)]
    assert all(r["c"] == "" and r["backward_iters"] == "" for r in rows if r["keyframe"] == "False")
    doc = json.loads((run / "run.json").read_text())
    assert doc["frames_tracked"] == 10 and doc["evaluated_frames"] == 10
    assert doc["transitions"]["between_frames"] == 6 and doc["transitions"]["window_refinements"] == 3
    assert doc["confidence_spearman_rot"] is not None  # c_k against the keyframes' own transitions


def test_a_keyframed_run_resumed_from_a_checkpoint_ends_as_the_uninterrupted_one(seq, tmp_path):
    src = open_source(seq)
    cfg = load_config("default", SETTINGS + ["keyframe_every=3"])
    torch.manual_seed(0)
    np.random.seed(0)
    whole = track_frames(Tracker(src.intrinsics, cfg, n_frames=len(src)), src, 0, len(src)).result()

    torch.manual_seed(0)
    np.random.seed(0)
    part = track_frames(Tracker(src.intrinsics, cfg, n_frames=len(src)), src, 0, 5)  # stopped between keyframes
    assert len(part.between) == 3
    result = track_frames(through_checkpoint(part, src, 5, tmp_path), src, 5, len(src)).result()
    np.testing.assert_array_equal(result.timestamps, whole.timestamps)
    assert np.abs(result.poses_c2w - whole.poses_c2w).max() <= 1e-9



def test_monocular_input_pairs_the_first_frame_with_a_keyframe_to_come(seq, monkeypatch):
    """The initial pair is searched among the frames that will be keyframes, as at N times the stride: at 30 fps
    the next 12 frames are too short a baseline."""
    import rrto_slam.depth.monocular as monocular

    seen, original = {}, monocular.initial_depth

    def initial_depth(rgb, ahead, *args, **kwargs):
        seen["positions"] = [p for p, _ in ahead]
        return original(rgb, ahead, *args, **kwargs)

    monkeypatch.setattr(monocular, "initial_depth", initial_depth)
    src = open_source(seq / "video.mp4")
    cfg = load_config("default", SETTINGS + ["keyframe_every=3", "geometric.init_max_frames=3"])
    tracker = Tracker(src.intrinsics, cfg, n_frames=len(src), depth="geometric")
    tracker.step(src[0], 0, lambda n: [(p, src[p].rgb) for p in range(1, min(len(src), 1 + n))])
    assert seen["positions"] == [3, 6, 9]
    assert tracker.depth_source.init_pair["partner_position"] in (3, 6, 9)


def test_a_long_video_rate_sequence_tracked_frame_by_frame_gets_a_hint(tmp_path, caplog):
    import logging

    from rrto_slam.pipeline import _hint_keyframes, frame_rate
    from rrto_slam.synthetic import write_sequence

    write_sequence(tmp_path, frames=110, width=32, height=24, seed=0, motion="smooth", video=False)
    hints = []
    for stride, overrides in ((1, []), (1, ["keyframe_every=5"]), (5, [])):
        src = open_source(tmp_path, stride=stride)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="rrto_slam"):
            _hint_keyframes(src, load_config("default", overrides))
        hints.append([r.getMessage() for r in caplog.records if "--keyframe-every" in r.getMessage()])
    assert frame_rate(open_source(tmp_path)) == pytest.approx(30.0, rel=1e-3)
    assert len(hints[0]) == 1 and "--keyframe-every 5" in hints[0][0]  # 30 fps, 110 frames, frame by frame
    assert hints[1] == [] and hints[2] == []  # keyframes asked for; 22 frames at 6 fps


def test_a_frame_that_moved_too_far_from_its_keyframe_becomes_one(seq, monkeypatch):
    """``keyframe_px``: a frame between keyframes whose motion from its keyframe moves the image by more than that
    many pixels (of a 160-pixel-wide image) is tracked as a keyframe instead."""
    from rrto_slam.geometry import se3_log
    from rrto_slam.optim.lm import step_pixels

    src = open_source(seq)
    seen = []

    def moved_too_far(self, rec):  # the motion the rule measures, at the keyframe's local model's median depth,
        # in pixels of a 160-wide image (Intrinsics.pixels_of_width: never fewer than the image's own)
        px = step_pixels(se3_log(rec.delta), self.cam.focal, self.local.median_depth) / max(1.0, self.cam.width / 160)
        seen.append((rec.position, px))
        return original(self, rec)

    original = Tracker._moved_too_far
    monkeypatch.setattr(Tracker, "_moved_too_far", moved_too_far)

    def run(px):
        seen.clear()
        cfg = load_config("default", SETTINGS + ["keyframe_every=4", f"keyframe_px={px}"])
        tracker = Tracker(src.intrinsics, cfg, n_frames=len(src))
        for p in range(len(src)):
            tracker.step(src[p], p)
        return tracker, dict(seen)

    fixed, _ = run(0)  # off: the interval alone
    assert [r.position for r in fixed.records] == [0, 4, 8] and fixed.counts["promoted_keyframes"] == 0
    every, _ = run(1e-3)  # every frame moves more than that: each is a keyframe
    assert [r.position for r in every.records] == list(range(10)) and not every.between
    assert every.counts["promoted_keyframes"] == 9 and every.counts["between_frames"] == 0
    _, motion = run(1e6)
    threshold = float(np.median(list(motion.values())))
    some, motion = run(threshold)
    keys = {r.position for r in some.records}
    assert 0 < some.counts["promoted_keyframes"] < 9 and len(keys) > 3
    for position, px in motion.items():  # a keyframe exactly where the motion passed the threshold
        assert (position in keys) == (px > threshold)
