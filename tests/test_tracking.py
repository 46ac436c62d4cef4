"""Front end on synthetic pairs with exact ground truth."""

import numpy as np
import pytest
import torch

from rrto_slam.config import Config, load_config
from rrto_slam.data import open_source
from rrto_slam.geometry import se3_exp, se3_log
from rrto_slam.render import render
from rrto_slam.tracking import build_local_model, track_pose


def _pair(synth, k=0):
    src = open_source(synth)
    f0, f1 = src[k], src[k + 1]
    gt = torch.from_numpy(np.linalg.inv(f1.pose_c2w) @ f0.pose_c2w)
    return src.intrinsics, f0, f1, gt


def _errors(delta, gt):
    e = se3_log(torch.linalg.inv(gt) @ delta)
    return float(e[3:].norm()), float(np.degrees(float(e[:3].norm())))


def test_local_model_fits_its_frame_with_positions_frozen(synth_smooth):
    cam, f0, _, _ = _pair(synth_smooth)
    cfg = Config().local
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg)
    assert lm.psnr >= cfg.psnr_target or lm.iters == cfg.max_iters
    assert lm.psnr > 35
    # centres are exactly the back-projected pixels
    pts = cam.backproject_depth(torch.from_numpy(f0.depth)).reshape(-1, 3)
    assert torch.allclose(lm.cloud.means, pts)


@pytest.mark.parametrize("lambda_depth", [0.0, 1.0])
def test_gn_tracks_a_synthetic_pair(synth_smooth, lambda_depth):
    cam, f0, f1, gt = _pair(synth_smooth)
    cfg = load_config("default", [f"tracking.lambda_depth={lambda_depth}"])
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    res = track_pose(lm.cloud, cam, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), torch.eye(4),
                     cfg.tracking, median_depth=lm.median_depth)
    motion_t, motion_r = _errors(torch.eye(4, dtype=torch.float64), gt)
    err_t, err_r = _errors(res.delta, gt)
    assert motion_t > 0.02  # the pair really moves
    assert err_t < 0.25 * motion_t and err_r < 0.25 * motion_r, (err_t, err_r, motion_t, motion_r)


def test_steps_stretch_where_the_depth_term_is_on_and_stay_plain_on_colour_alone(synth_smooth):
    """``tracking.step_stretch`` lengthens the solves with a depth term (as accurate; on these near-quadratic
    synthetic costs a step goes most of the way, so it changes little, and ``test_kernels.py`` measures the rule
    where it matters) and leaves a colour-alone solve (monocular input) exactly as plain Levenberg-Marquardt has
    it: there, longer steps slid a synthetic monocular video's poses along the rotation / translation ambiguity."""
    cam, f0, f1, gt = _pair(synth_smooth, 2)
    plain, stretched = (load_config("default", [f"tracking.step_stretch={s}"]) for s in (1, 2))
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, plain.local)
    rgb, depth = torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth)
    runs = {(s, d is not None): track_pose(lm.cloud, cam, rgb, d, torch.eye(4), cfg.tracking,
                                           median_depth=lm.median_depth)
            for s, cfg in ((1, plain), (2, stretched)) for d in (depth, None)}
    assert torch.equal(runs[1, False].delta, runs[2, False].delta) and runs[1, False].iters == runs[2, False].iters
    assert not torch.equal(runs[1, True].delta, runs[2, True].delta)
    assert _errors(runs[2, True].delta, gt)[0] < 1.1 * _errors(runs[1, True].delta, gt)[0] + 1e-4


def test_gn_is_exact_on_a_target_rendered_from_the_model(synth_smooth):
    cam, f0, _, gt = _pair(synth_smooth)
    cfg = Config()
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    with torch.no_grad():
        target = render(lm.cloud, cam, gt.float()).rgb
    res = track_pose(lm.cloud, cam, target, None, torch.eye(4), cfg.tracking, median_depth=lm.median_depth)
    err_t, err_r = _errors(res.delta, gt)
    assert err_t < 1e-4 and err_r < 1e-2


def test_adam_solver_reduces_the_error(synth_smooth):
    cam, f0, f1, gt = _pair(synth_smooth)
    cfg = load_config("paper-tanks", ["tracking.iters=60", "local.max_iters=60"])
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    res = track_pose(lm.cloud, cam, torch.from_numpy(f1.rgb), None, torch.eye(4), cfg.tracking)
    motion_t, _ = _errors(torch.eye(4, dtype=torch.float64), gt)
    assert res.iters == 60
    assert _errors(res.delta, gt)[0] < 0.7 * motion_t


def test_unknown_solver():
    with pytest.raises(ValueError, match="unknown tracking solver"):
        cfg = Config().tracking
        cfg.solver = "sgd"
        track_pose(None, None, torch.zeros(2, 2, 3), None, torch.eye(4), cfg)


def test_left_perturbation_convention():
    xi = torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    base = se3_exp(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    # exp(xi) @ base rotates the translated pose about the origin of the target frame
    out = se3_exp(xi) @ base
    assert torch.allclose(out[:3, 3], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_depth_term_ignores_splats_lifted_from_filled_holes(synth_smooth):
    """A hole filled with wrong depth must not pull the pose: the depth term compares measured splats only (the
    target's edges compared too, so that this exclusion alone acts)."""
    cam, f0, f1, gt = _pair(synth_smooth)
    cfg = load_config("default", ["tracking.lambda_depth=50", "tracking.depth_edge=0"])
    depth = torch.from_numpy(f0.depth).clone()
    measured = torch.ones_like(depth, dtype=torch.bool)
    h, w = depth.shape
    measured[:, : w // 3] = False  # a third of the frame was a hole, filled 5 % too far (inside the Huber band)
    depth[~measured] *= 1.05
    lm = build_local_model(torch.from_numpy(f0.rgb), depth, cam, cfg.local, measured=measured)
    assert lm.measured is not None and int(lm.measured.sum()) == int(measured.sum())
    errs = {}
    for name, splats in (("all", None), ("measured", lm.measured)):
        res = track_pose(lm.cloud, cam, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), torch.eye(4),
                         cfg.tracking, median_depth=lm.median_depth, depth_splats=splats)
        errs[name] = _errors(res.delta, gt)
    motion_t, _ = _errors(torch.eye(4, dtype=torch.float64), gt)
    assert errs["measured"][0] < 0.1 * motion_t, errs
    assert errs["measured"][0] < 0.5 * errs["all"][0], errs


def test_finest_level_depth_weight_settles_a_colour_bias(synth_smooth):
    """Colour shifted by a pixel against the depth (a colour-depth disagreement, as on 7-Scenes' fast pans): with
    a strong depth weight at the finest level the rotation follows the geometry, and the translation error shrinks
    (its component parallel to the walls, which depth cannot see, stays with colour)."""
    cam, f0, f1, gt = _pair(synth_smooth)
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, Config().local)
    shifted = torch.from_numpy(np.roll(f1.rgb, 1, axis=1).copy())
    errs = {}
    for fine in ("null", "1000"):
        cfg = load_config("default", ["tracking.lambda_depth=1", f"tracking.lambda_depth_fine={fine}"])
        res = track_pose(lm.cloud, cam, shifted, torch.from_numpy(f1.depth), torch.eye(4), cfg.tracking,
                         median_depth=lm.median_depth)
        errs[fine] = _errors(res.delta, gt)
    assert errs["1000"][1] < 0.25 * errs["null"][1], errs
    assert errs["1000"][0] < 0.75 * errs["null"][0], errs


def test_full_resolution_depth_weight_only_where_the_depth_term_is_on():
    from rrto_slam.tracking.pose import level_config

    cfg = load_config("default", ["tracking.lambda_depth=0"]).tracking
    assert cfg.lambda_depth_fine == 100 and level_config(cfg, 1).lambda_depth == 0
    on = load_config("default").tracking
    assert level_config(on, 1).lambda_depth == 100 and level_config(on, 2).lambda_depth == 10


@pytest.mark.parametrize("measured_only", [True, False])
def test_tracker_marks_the_splats_lifted_from_measured_depth(synth_smooth, measured_only):
    import dataclasses

    from rrto_slam.pipeline import Tracker

    src = open_source(synth_smooth)
    cfg = load_config("default", ["local.max_iters=2", "mapping.replay_iters=1",
                                  f"tracking.measured_depth_only={str(measured_only).lower()}"])
    frame = src[0]
    depth = frame.depth.copy()
    depth[:20, :30] = 0.0  # a hole the local model fills from its neighbours
    tracker = Tracker(src.intrinsics, cfg, n_frames=len(src))
    tracker.step(dataclasses.replace(frame, depth=depth))
    if measured_only:
        assert tracker.local.measured is not None
        np.testing.assert_array_equal(tracker.local.measured.numpy(), (depth > 0).reshape(-1))
    else:
        assert tracker.local.measured is None
    assert len(tracker.local.cloud.means) == depth.size  # the hole still gets splats (for colour)


def test_turned_starts_keep_the_camera_centre():
    from rrto_slam.geometry import invert, rotation_angle
    from rrto_slam.tracking.pose import turned_starts

    init = se3_exp(torch.tensor([0.01, -0.02, 0.03, 0.05, 0.0, -0.02], dtype=torch.float64))
    starts = turned_starts(init, [4.0, 8.0])
    assert len(starts) == 24  # {-8, -4, 0, 4, 8}^2 without (0, 0)
    centre = invert(init)[:3, 3]
    angles = set()
    for s in starts:
        assert torch.allclose(invert(s)[:3, 3], centre, atol=1e-12)
        angles.add(round(float(np.degrees(rotation_angle((s[:3, :3] @ init[:3, :3].T).numpy()))), 3))
    assert min(angles) == pytest.approx(4.0) and max(angles) == pytest.approx(np.hypot(8, 8), abs=0.1)
    rolled = turned_starts(init, [4.0, 8.0], [8.0])
    assert len(rolled) == 26 and all(torch.equal(a, b) for a, b in zip(rolled, starts))
    for s, sign in zip(rolled[24:], (1, -1)):
        turn = s[:3, :3] @ init[:3, :3].T  # about the optical axis: z stays, the image rolls by 8 degrees
        assert torch.allclose(turn[:, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12)
        assert float(turn[1, 0]) == pytest.approx(sign * np.sin(np.radians(8.0)))
        assert torch.allclose(invert(s)[:3, 3], centre, atol=1e-12)


def test_start_search_recovers_a_shaken_gaze(synth_smooth):
    """The gaze jumps 7 degrees (yaw) and 3 (pitch) between two frames, the camera barely moves: beyond the
    coarsest level's basin from identity; the start search puts it back in, and the solve lands on it."""
    cam, f0, _, _ = _pair(synth_smooth)
    cfg = load_config("default")
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    truth = se3_exp(torch.tensor([np.radians(3.0), np.radians(-7.0), 0.0, 0.004, 0.0, 0.0], dtype=torch.float64))
    with torch.no_grad():
        target = render(lm.cloud, cam, truth.float()).rgb
    plain_cfg = load_config("default", ["tracking.start_search_deg=[]"]).tracking
    plain = track_pose(lm.cloud, cam, target, None, torch.eye(4), plain_cfg, median_depth=lm.median_depth)
    searched_cfg = load_config("default", ["tracking.start_search_deg=[4,8]"]).tracking
    searched = track_pose(lm.cloud, cam, target, None, torch.eye(4), searched_cfg, median_depth=lm.median_depth)
    assert _errors(plain.delta, truth)[1] > 2.0  # without the search the solve stays out of the basin
    err_t, err_r = _errors(searched.delta, truth)
    assert err_r < 0.05 and err_t < 1e-3, (err_t, err_r)
    assert plain.turned_deg == 0.0 and 4.0 <= searched.turned_deg <= 8.0 * np.sqrt(2)


def test_start_search_keeps_a_good_start(synth_smooth):
    from rrto_slam.tracking.pose import search_start

    cam, f0, f1, gt = _pair(synth_smooth)
    cfg = load_config("default", ["tracking.start_search_deg=[4,8]"])
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    start, turned, _, _ = search_start(lm.cloud, cam, torch.from_numpy(f1.rgb), gt, cfg.tracking, "auto")
    assert torch.equal(start, gt.double()) and turned == 0.0


@pytest.mark.parametrize("depth_term", [False, True])
def test_a_colour_only_solve_starts_its_finest_level_in_its_own_compositing_order(synth_smooth, monkeypatch,
                                                                                 depth_term):
    """Colour alone depends on the compositing order: without a depth term the full-resolution level, which sets
    the pose, linearises first at a render in the order at the pose it starts from; the coarser levels, and every
    level with a depth term (which does not depend on the order), carry the previous level's last trial render
    over, in the order of the solve's start."""
    from rrto_slam.tracking.pose import AlignmentLevel

    # pair 1: its middle level ends on an accepted step (pair 0's ends on a failed one, whose render is not handed on)
    cam, f0, f1, _ = _pair(synth_smooth, 1)
    cfg = load_config("default", [] if depth_term else ["tracking.lambda_depth=0"])
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, cfg.local)
    starts = []  # per level, at its first linearisation: (level, the order it used, the order at its pose)
    linearise = AlignmentLevel.normal_equations

    def spy(self, delta, steps, probe=None):
        lin = linearise(self, delta, steps, probe)
        if not any(level is self for level, _, _ in starts):
            starts.append((self, lin.aux[2], self.order_at(delta)))
        return lin

    monkeypatch.setattr(AlignmentLevel, "normal_equations", spy)
    track_pose(lm.cloud, cam, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), torch.eye(4), cfg.tracking,
               median_depth=lm.median_depth)
    assert len(starts) == len(cfg.tracking.pyramid)
    own = [torch.equal(used, at_pose) for _, used, at_pose in starts]
    assert own[0] and not own[1]  # the pose moved during the first level, the order did not follow it
    assert torch.equal(starts[1][1], starts[0][1])
    assert own[-1] != depth_term


def test_the_depth_term_compares_surfaces_not_edges_or_hole_borders():
    """``tracking.depth_edge``: a pixel whose 3x3 neighbourhood spreads by more than that fraction of its depth, or
    touches a pixel with no measurement, is not compared; a slanted surface is."""
    from rrto_slam.tracking.pose import compared_depth

    depth = np.tile(1.0 + 0.004 * np.arange(12), (10, 1))  # a slanted wall: 0.4 % per pixel
    depth[:, 8:] = 2.0  # ... in front of a wall twice as far
    depth[2, 2] = 0.0  # a hole
    kept = compared_depth(torch.from_numpy(depth), 0.05).numpy()
    dropped = kept == 0
    assert dropped[:, 7:9].all() and not dropped[:, 9:].any()  # both sides of the edge, nothing behind it
    assert dropped[1:4, 1:4].all() and dropped.sum() == 9 + 2 * 10  # the hole and its border
    assert np.array_equal(kept[~dropped], depth[~dropped])
    assert torch.equal(compared_depth(torch.from_numpy(depth), 0.0), torch.from_numpy(depth))
    # the spread is stated for a 160-pixel-wide image: a steeper wall (4 % per pixel, 8 % over a neighbourhood) is
    # kept in an image half as wide, whose pixels see twice the angle, and left out there and in wider ones
    steep = torch.from_numpy(np.tile(1.0 + 0.04 * np.arange(12), (10, 1)))
    assert (compared_depth(steep, 0.05, width=80) > 0).all()
    for width in (160, 640):
        assert (compared_depth(steep, 0.05, width=width)[:, 1:-1] == 0).all()  # the border columns see one side only


def test_with_depth_edges_left_out_the_gauss_newton_step_is_nearer_the_best_along_it(tmp_path):
    """Next to a depth edge, and on a steep slope, the bilinear look-up's slope carries residuals out of the Huber and
    cut-off ranges within a fraction of a pixel, so the quadratic model overstates the cost's curvature and the
    Gauss-Newton step falls short of the cost's minimum along it (on 7-Scenes by about half: tools/gn_steps.py).
    Measured on synthetic pairs at the tracking resolution, from off their true pose: where a parabola through the
    cost at 0, 1 and 2 steps has its minimum."""
    import dataclasses

    from rrto_slam.synthetic import write_sequence
    from rrto_slam.tracking.pose import AlignmentLevel, fd_steps, level_config

    write_sequence(tmp_path, frames=11, width=160, height=120, seed=3, motion="smooth", video=False)
    src = open_source(tmp_path)
    cfg = load_config("default")
    pairs = range(0, 10, 2)
    lms = [build_local_model(torch.from_numpy(src[k].rgb), torch.from_numpy(src[k].depth), src.intrinsics, cfg.local)
           for k in pairs]

    def best_multiple(spread):
        tracking = level_config(dataclasses.replace(cfg.tracking, depth_edge=spread), 1)
        out = []
        for lm, k in zip(lms, pairs):
            f0, f1 = src[k], src[k + 1]
            level = AlignmentLevel(lm.cloud, src.intrinsics, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), 1,
                                   tracking, "cpu")
            x = se3_exp(torch.tensor([0.01, -0.008, 0.005, 0.01, 0.006, -0.008], dtype=torch.float64)) @ \
                torch.from_numpy(np.linalg.inv(f1.pose_c2w) @ f0.pose_c2w)
            lin = level.normal_equations(x, fd_steps(tracking, lm.median_depth))
            step = -torch.linalg.solve(lin.hess, lin.grad)
            c0, c1, c2 = (level.trial(se3_exp(t * step) @ x, lin.aux)[0] for t in (0.0, 1.0, 2.0))
            out.append((3 * c0 - 4 * c1 + c2) / (2 * (c0 - 2 * c1 + c2)))  # the parabola's minimum, in steps
        return float(np.mean(out))

    every, surfaces = best_multiple(0.0), best_multiple(cfg.tracking.depth_edge)
    assert surfaces < 1.55 and every > surfaces + 0.1, (every, surfaces)
