"""The sparse-feature start: ORB + PnP-RANSAC on a turn beyond the photometric basin, as a candidate the solver
keeps only where it fits better, and its columns in frames.csv."""

import csv

import numpy as np
import pytest
import torch

from rrto_slam.cli import main
from rrto_slam.config import load_config
from rrto_slam.geometry import invert, rotation_angle, se3_exp, se3_log
from rrto_slam.render import render
from rrto_slam.synthetic import camera_path, default_intrinsics, make_scene, render_view
from rrto_slam.tracking import build_local_model, feature_delta, track_pose
from rrto_slam.tracking.pose import search_start


def _errors(delta, truth):
    e = np.linalg.inv(np.asarray(truth, np.float64)) @ np.asarray(delta, np.float64)
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e[:3, :3])))


@pytest.fixture(scope="module")
def big_turn():
    """Two views of the synthetic room 160x120 apart by an 18-degree yaw, 10 of roll and 3 cm: beyond the
    photometric solve's basin from identity and beyond the gaze search's 8-degree turns."""
    cam = default_intrinsics(160, 120)
    scene = make_scene(2)
    c2w0 = camera_path(2, 2, "smooth")[0]
    truth = se3_exp(torch.tensor([0.0, np.radians(18.0), np.radians(10.0), 0.03, 0.0, 0.01],
                                 dtype=torch.float64)).numpy()  # Delta_{0->1}: camera 0 -> camera 1 coordinates
    c2w1 = c2w0 @ np.linalg.inv(truth)
    rgb0, depth0 = render_view(scene, cam, c2w0)
    rgb1, depth1 = render_view(scene, cam, c2w1)
    return cam, rgb0, depth0, rgb1, truth, depth1


def test_feature_pnp_recovers_a_large_turn(big_turn):
    cam, rgb0, depth0, rgb1, truth, _ = big_turn
    est = feature_delta(rgb0, depth0, rgb1, cam)
    assert est is not None and est.inliers >= 30 and est.inliers <= est.matches
    err_t, err_r = _errors(est.delta, truth)
    # a start inside the photometric basin, not the answer: a fraction of a degree of turn, traded against a few
    # centimetres of sideways motion at the room's 2 m (what 160x120 keypoints resolve)
    assert err_r < 1.0 and err_t < 0.06, (err_t, err_r)
    again = feature_delta(rgb0, depth0, rgb1, cam)
    assert np.array_equal(again.delta, est.delta)  # RANSAC is seeded


@pytest.mark.parametrize("width, px_width, patch, ransac_px", [(160, 160, 15, 2.0), (320, 160, 30, 4.0),
                                                               (320, 0, 15, 2.0)])
def test_the_feature_settings_keep_their_angle_of_view_at_finer_images(monkeypatch, width, px_width, patch,
                                                                       ransac_px):
    """``features.patch`` and ``features.ransac_px`` count pixels of a ``features.px_width``-wide image (0: of the
    image tracked), as the tracker's stop does; and the big turn is found at 320x240 as at 160x120."""
    from dataclasses import replace

    import cv2

    from rrto_slam.config import FeatureConfig

    seen = {}
    orb, pnp = cv2.ORB_create, cv2.solvePnPRansac

    def orb_create(**kw):
        seen["patch"] = kw["patchSize"]
        return orb(**kw)

    def solve(*args, **kw):
        seen["ransac_px"] = kw["reprojectionError"]
        return pnp(*args, **kw)

    monkeypatch.setattr(cv2, "ORB_create", orb_create)
    monkeypatch.setattr(cv2, "solvePnPRansac", solve)
    cam = default_intrinsics(width, 120 * width // 160)
    scene = make_scene(2)
    c2w0 = camera_path(2, 2, "smooth")[0]
    truth = se3_exp(torch.tensor([0.0, np.radians(18.0), np.radians(10.0), 0.03, 0.0, 0.01],
                                 dtype=torch.float64)).numpy()
    rgb0, depth0 = render_view(scene, cam, c2w0)
    rgb1, _ = render_view(scene, cam, c2w0 @ np.linalg.inv(truth))
    est = feature_delta(rgb0, depth0, rgb1, cam, replace(FeatureConfig(), px_width=px_width))
    assert seen == {"patch": patch, "ransac_px": ransac_px}
    err_t, err_r = _errors(est.delta, truth)
    assert err_r < 1.0 and err_t < 0.06, (err_t, err_r)


def test_agreement_tells_the_motion_from_a_wrong_minimum(big_turn):
    """c_k's feature term: a transition that explains the matches scores near 1, one that stayed near the start
    (the shared wrong minimum a cycle check cannot see) near 0."""
    cam, rgb0, depth0, rgb1, truth, _ = big_turn
    est = feature_delta(rgb0, depth0, rgb1, cam)
    assert est.agreement(est.delta, cam, 1.0) == 1.0  # PnP's own pose is the reference score
    assert est.agreement(truth, cam, 1.0) > 0.8
    assert est.agreement(np.eye(4), cam, 1.0) < 0.05
    half_turn = se3_exp(0.5 * se3_log(torch.from_numpy(truth))).numpy()  # half way: a solve that stopped short
    assert est.agreement(half_turn, cam, 1.0) < 0.05


def test_agreement_grades_small_errors(big_turn):
    """The term ranks transitions that are near the motion too: it falls steadily as a tracked transition turns away
    from the true one by a fraction of a degree, or slides by a few centimetres at the room's 2 m; this is what
    lets c_k rank a hand-held sequence's transitions by their error, where nearly every solve finds the turn."""
    cam, rgb0, depth0, rgb1, truth, _ = big_turn
    est = feature_delta(rgb0, depth0, rgb1, cam)
    for axis, sizes in ((1, (0.0, 0.002, 0.004, 0.008, 0.016)), (3, (0.0, 0.005, 0.01, 0.02, 0.04))):  # yaw, sideways
        scores = []  # the largest is about two pixels at the room's 2 m
        for size in sizes:
            xi = torch.zeros(6, dtype=torch.float64)
            xi[axis] = size
            scores.append(est.agreement(se3_exp(xi).numpy() @ truth, cam, 1.0))
        assert all(a > b for a, b in zip(scores, scores[1:])), (axis, scores)
        assert scores[0] > 0.8 and scores[-1] < 0.5 * scores[0], (axis, scores)


def test_no_estimate_without_texture_or_depth(big_turn):
    cam, rgb0, depth0, rgb1, _, _ = big_turn
    flat = np.full_like(rgb0, 0.5)
    assert feature_delta(flat, depth0, flat, cam) is None
    assert feature_delta(rgb0, np.zeros_like(depth0), rgb1, cam) is None


def test_the_solver_starts_from_the_candidate_only_where_it_fits_better(big_turn):
    cam, rgb0, depth0, rgb1, truth, depth1 = big_turn
    cfg = load_config("default")
    lm = build_local_model(torch.from_numpy(rgb0), torch.from_numpy(depth0), cam, cfg.local)
    target = torch.from_numpy(rgb1)
    est = torch.from_numpy(feature_delta(rgb0, depth0, rgb1, cam).delta)
    eye = torch.eye(4, dtype=torch.float64)
    depth = torch.from_numpy(depth1)
    plain = track_pose(lm.cloud, cam, target, depth, eye, cfg.tracking, median_depth=lm.median_depth)
    assert _errors(plain.delta, truth)[1] > 5.0 and not plain.from_candidate  # lost from identity
    res = track_pose(lm.cloud, cam, target, depth, eye, cfg.tracking, median_depth=lm.median_depth,
                     candidates=[est])
    assert res.from_candidate
    err_t, err_r = _errors(res.delta, truth)
    assert err_r < 0.5 and err_t < 0.01, (err_t, err_r)
    # a candidate worse than the start is not taken
    with torch.no_grad():
        at_truth = render(lm.cloud, cam, torch.from_numpy(truth).float()).rgb
    wrong = se3_exp(torch.tensor([0.0, -0.3, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    start, _, from_candidate, _ = search_start(lm.cloud, cam, at_truth, torch.from_numpy(truth), cfg.tracking, "auto",
                                            [wrong])
    assert not from_candidate and torch.allclose(invert(start) @ torch.from_numpy(truth), eye, atol=0.2)


def test_feature_columns_in_frames_csv(synth_smooth, tmp_path):
    for variant, expect in (("rrto-graph", True), ("rrto-graph-photometric-start", False)):
        run = tmp_path / variant
        assert main(["track", str(synth_smooth), "--variant", variant, "--config", "fast", "--max-frames", "3",
                     "--out", str(run), "--no-progress"]) == 0
        with open(run / "frames.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if expect:
            assert all(int(r["feature_inliers"]) > 0 for r in rows[1:]) and rows[0]["feature_inliers"] == ""
            assert {r["feature_start"] for r in rows[1:]} <= {"True", "False"}
        else:
            assert all(r["feature_inliers"] == "" and r["feature_start"] == "" for r in rows)
