"""Monocular geometric depth (DESIGN section 4): triangulation, the initial pair, rotation and standstill."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from rrto_slam.config import GeometricDepthConfig
from rrto_slam.depth.geometric import complete_depth, initial_depth, triangulate_flow
from rrto_slam.synthetic import camera_path, default_intrinsics, make_scene, render_view

W, H = 96, 72


@pytest.fixture(scope="module")
def scene():
    return make_scene(0), default_intrinsics(W, H), camera_path(16, 0, "smooth")


def _exact_flow(depth, cam, delta):
    """Flow a->b of a's pixels with depth ``depth`` under ``delta`` (X_b = R X_a + t)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(cam.K).T * depth[..., None]
    pb = pts @ delta[:3, :3].T + delta[:3, 3]
    uv = pb @ cam.K.T
    return np.stack([uv[..., 0] / uv[..., 2] - xs, uv[..., 1] / uv[..., 2] - ys], -1).astype(np.float32)


def _rel(c2w_a, c2w_b):
    return np.linalg.inv(c2w_b) @ c2w_a  # world-to-camera convention: X_b = delta X_a


def test_triangulation_of_exact_flow_recovers_depth(scene):
    sc, cam, path = scene
    _, depth = render_view(sc, cam, path[0])
    delta = _rel(path[0], path[6])
    geo = triangulate_flow(_exact_flow(depth, cam, delta), np.ones((H, W), bool), cam, delta, 0.5)
    assert geo.valid.mean() > 0.8
    np.testing.assert_allclose(geo.depth[geo.valid], depth[geo.valid], rtol=1e-4)
    assert (geo.parallax_deg[~geo.valid] < 0.5 + 1e-6).all() or not (~geo.valid).any()


def test_pure_rotation_triangulates_nothing(scene):
    sc, cam, path = scene
    _, depth = render_view(sc, cam, path[0])
    delta = np.eye(4)
    delta[:3, :3] = cv2.Rodrigues(np.radians([0.0, 3.0, 0.0]))[0]
    geo = triangulate_flow(_exact_flow(depth, cam, delta), np.ones((H, W), bool), cam, delta, 0.5)
    assert not geo.valid.any()  # no parallax: masked, not guessed


def test_initial_pair_skips_a_still_start_and_fixes_the_scale(scene):
    sc, cam, path = scene
    rgb0, depth0 = render_view(sc, cam, path[0])
    still = [(p, rgb0.copy()) for p in (1, 2, 3)]  # the camera has not moved yet
    moving = [(3 + j, render_view(sc, cam, path[j])[0]) for j in range(1, 12)]
    pair = initial_depth(rgb0, still + moving, cam, GeometricDepthConfig())
    assert pair.partner > 3 and pair.median_parallax_deg >= 1.5
    valid = pair.depth > 0
    assert valid.mean() > 0.5
    assert np.median(pair.depth[valid]) == pytest.approx(1.0)  # the scale: median depth of frame 0 is 1
    scale = np.median(depth0[valid] / pair.depth[valid])
    rel = np.abs(pair.depth[valid] * scale - depth0[valid]) / depth0[valid]
    assert np.median(rel) < 0.05  # 3.3 % at 96x72 and 1.7 degrees; 0.7 % at 160x120


def test_initial_pair_without_parallax_is_flat_with_a_warning(scene, caplog):
    sc, cam, path = scene
    rgb0, _ = render_view(sc, cam, path[0])
    turned = []
    for j in range(1, 5):
        pose = path[0].copy()
        pose[:3, :3] = pose[:3, :3] @ cv2.Rodrigues(np.radians([0.0, 1.0 * j, 0.0]))[0]
        turned.append((j, render_view(sc, cam, pose)[0]))
    with caplog.at_level(logging.WARNING):
        pair = initial_depth(rgb0, turned, cam, GeometricDepthConfig(init_max_frames=4))
    # a turn on the spot triangulates nothing: no partner is taken, and frame 0 starts flat at depth 1
    assert pair.partner == 0 and pair.median_parallax_deg == 0.0
    assert (pair.depth == 1.0).all()
    assert any("no parallax" in r.message for r in caplog.records)


def test_complete_depth_prefers_the_model_and_masks_the_rest(scene):
    sc, cam, path = scene
    rgb, depth = render_view(sc, cam, path[4])
    earlier, _ = render_view(sc, cam, path[0])
    alpha = np.zeros((H, W), np.float32)
    alpha[:, : W // 2] = 1.0  # the model covers the left half, with the right depth
    rendered = np.where(alpha > 0, depth, 0.0).astype(np.float32)
    to_earlier = _rel(path[4], path[0])
    out, frac = complete_depth(rendered, alpha, rgb, earlier, to_earlier, cam, GeometricDepthConfig())
    assert (out[:, : W // 2] == rendered[:, : W // 2]).all() and frac["rendered"] == pytest.approx(0.5)
    assert frac["agreement"] == pytest.approx(1.0, abs=0.05)
    right = out[:, W // 2:]
    ok = right > 0
    assert 0.3 < ok.mean() and frac["triangulated"] > 0.1
    rel = np.abs(right[ok] - depth[:, W // 2:][ok]) / depth[:, W // 2:][ok]
    assert np.median(rel) < 0.06  # 4.2 % at 96x72: the tracked pose carries the scale, metres in, metres out


def test_a_triangulation_at_the_wrong_scale_is_refused(scene):
    """A baseline that is wrong (here: half the true one) triangulates at half the model's depth: refused whole."""
    sc, cam, path = scene
    rgb, depth = render_view(sc, cam, path[4])
    earlier, _ = render_view(sc, cam, path[0])
    alpha = np.zeros((H, W), np.float32)
    alpha[:, : W // 2] = 1.0
    rendered = np.where(alpha > 0, depth, 0.0).astype(np.float32)
    wrong = _rel(path[4], path[0])
    wrong[:3, 3] *= 0.5
    out, frac = complete_depth(rendered, alpha, rgb, earlier, wrong, cam, GeometricDepthConfig())
    assert frac["agreement"] == pytest.approx(2.0, rel=0.1) and frac["triangulated"] == 0.0  # model / triangulated
    assert (out[:, W // 2:] == 0).all()  # masked, not guessed
    out, frac = complete_depth(rendered, alpha, rgb, None, None, cam, GeometricDepthConfig())  # no baseline
    assert frac["triangulated"] == 0.0 and (out[:, W // 2:] == 0).all()


def test_monocular_video_with_a_still_stretch_and_a_turn_keeps_its_scale(tmp_path):
    """`track video.mp4` with no depth: completes, and the stretches without parallax do not rescale the scene."""
    from rrto_slam.cli import main
    from rrto_slam.file_interface import read_tum_trajectory
    from rrto_slam.synthetic import write_sequence

    seq = tmp_path / "seq"
    write_sequence(seq, frames=24, width=80, height=60, seed=1, motion="pauses")
    run = tmp_path / "run"
    assert main(["track", str(seq / "video.mp4"), "--out", str(run), "--no-progress", "--stride", "1",
                 "--variant", "photometric"]) == 0
    doc = json.loads((run / "run.json").read_text())
    assert doc["status"] == "complete" and doc["depth"] == "geometric" and doc["initial_pair"]["partner_position"] > 1
    _, est = read_tum_trajectory(run / "trajectory.txt")
    _, ref = read_tum_trajectory(seq / "groundtruth.txt")
    still, spin = range(8, 12), range(11, 18)  # _pause_schedule(24): at rest over frames 8..11, turns 11..17
    step_est = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    step_ref = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    before, after = slice(1, 7), slice(18, 23)
    s_before = step_est[before].sum() / step_ref[before].sum()
    s_after = step_est[after].sum() / step_ref[after].sum()
    assert s_after == pytest.approx(s_before, rel=0.25)  # one scale on both sides of the pauses
    standing = [k - 1 for k in list(still)[1:]]
    assert step_est[standing].max() < 0.25 * step_est[before].mean()  # standing still is seen as standing still
    from rrto_slam.geometry import rotation_angle

    def turned(poses):
        return sum(rotation_angle(poses[k - 1][:3, :3].T @ poses[k][:3, :3]) for k in list(spin)[1:])

    assert turned(est) == pytest.approx(turned(ref), rel=0.25)  # the turn on the spot is a turn
    from rrto_slam.evaluation import ate_rmse, path_length

    # 8.9 % of this short path (0.26 m, 11 of 24 frames without travel): at 80x60, tracking reads part of the
    # turn on the spot as sideways travel (the rotation / translation ambiguity of a narrow view)
    assert ate_rmse(est, ref, "sim3") < 0.10 * path_length(ref)



@pytest.mark.parametrize("width, px_width, factor", [(320, 160, 2.0), (640, 160, 4.0), (96, 160, 1.0), (320, 0, 1.0)])
def test_pixel_thresholds_count_pixels_of_a_160_wide_image(monkeypatch, width, px_width, factor):
    """The flow check and the essential matrix's RANSAC threshold are the same angle of view at every image size
    (at 320x240 one pixel of its own masked good flow: the 7-Scenes video ended at 0.19 m instead of 0.039 m),
    never finer than the image's own pixels; ``px_width`` 0 keeps them in the image's own pixels."""
    import rrto_slam.depth.geometric as geometric

    seen = {"check": [], "ransac": []}
    real_mask, real_pose = geometric.forward_backward_mask, geometric.essential_pose

    def mask(fw, bw, px):
        seen["check"].append(px)
        return real_mask(fw, bw, px)

    def pose(flow, m, cam, px, rng):
        seen["ransac"].append(px)
        return real_pose(flow, m, cam, px, rng)

    monkeypatch.setattr(geometric, "forward_backward_mask", mask)
    monkeypatch.setattr(geometric, "essential_pose", pose)
    height = width * 3 // 4
    cam = default_intrinsics(width, height)
    sc = make_scene(0)
    path = camera_path(8, 0, "smooth")
    rgb0, _ = render_view(sc, cam, path[0])
    rgb1, depth1 = render_view(sc, cam, path[6])
    cfg = GeometricDepthConfig(flow_check_px=1.0, ransac_px=1.5, px_width=px_width, init_max_frames=1)
    initial_depth(rgb0, [(1, rgb1)], cam, cfg)
    complete_depth(None, None, rgb1, rgb0, _rel(path[6], path[0]), cam, cfg)
    assert seen["check"] == [pytest.approx(1.0 * factor)] * 2
    assert seen["ransac"] == [pytest.approx(1.5 * factor)]
