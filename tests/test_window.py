"""Window refinement with frozen geometry (DESIGN section 1, step 6) on a synthetic window with exact poses."""

import numpy as np
import pytest
import torch

from rrto_slam.backend.window import consistency_loss, refine_window
from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.geometry import se3_exp, se3_log
from rrto_slam.tracking import build_local_model


@pytest.fixture(scope="module")
def window(synth_smooth):
    """Frames 0-3, a model of frame 0 (world = camera 0), exact poses and perturbed ones."""
    src = open_source(synth_smooth)
    frames = [src[i] for i in range(4)]
    c2w0 = frames[0].pose_c2w
    gt = [torch.from_numpy(np.linalg.inv(f.pose_c2w) @ c2w0) for f in frames]
    cfg = load_config("default")
    model = build_local_model(torch.from_numpy(frames[0].rgb), torch.from_numpy(frames[0].depth), src.intrinsics,
                              cfg.local).cloud
    gen = torch.Generator().manual_seed(1)
    noisy = [gt[0]] + [se3_exp(torch.cat([0.01 * torch.randn(3, generator=gen, dtype=torch.float64),
                                           0.01 * torch.randn(3, generator=gen, dtype=torch.float64)])) @ p
                       for p in gt[1:]]
    images = [torch.from_numpy(f.rgb) for f in frames]
    depths = [torch.from_numpy(f.depth) for f in frames]
    measured = [gt[i] @ torch.linalg.inv(gt[i - 1]) for i in range(1, 4)]
    return src.intrinsics, model, images, depths, gt, noisy, measured, cfg


def _pose_errors(poses, gt):
    return [float(se3_log(torch.linalg.inv(g) @ p).norm()) for p, g in zip(poses, gt)]


@pytest.mark.parametrize("solver", ["gn", "gn-two-levels", "adam"])
def test_refinement_moves_poses_only_and_towards_the_truth(window, solver):
    cam, model, images, depths, gt, noisy, measured, cfg = window
    if solver == "adam":
        cfg = load_config("paper-tanks", ["window.adam_iters=40", "window.lr=0.002"])
    if solver == "gn-two-levels":  # the levels hand each pose's final render on
        cfg = load_config("default", ["window.pyramid=[2,1]", "window.gn_iters=[5,5]"])
    before = {k: v.clone() for k, v in model.tensors().items()}
    res = refine_window(model, cam, images, depths, noisy, measured, [1.0, 0.9, 0.8], cfg.window, cfg.tracking,
                        median_depth=float(depths[0].median()))
    for k, v in model.tensors().items():  # the Gaussians are bitwise unchanged
        assert torch.equal(v, before[k]), k
    assert torch.equal(res.poses[0], noisy[0])  # the anchor does not move
    assert res.loss_after < res.loss_before
    err_before, err_after = _pose_errors(noisy[1:], gt[1:]), _pose_errors(res.poses[1:], gt[1:])
    assert sum(err_after) < 0.5 * sum(err_before), (err_before, err_after)


def test_consistency_loss_hand_computed():
    eye = torch.eye(4, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    step = eye.clone()
    step[:3, 3] = t
    poses = torch.stack([eye, step, step @ step])
    measured = torch.stack([step, step])
    assert float(consistency_loss(poses, measured, torch.ones(2, dtype=torch.float64))) == 0.0
    # second transition predicted 0.2 where 0.1 was tracked: |dt / s| = 1 -> SmoothL1 = (1 - 0.5) / 3 per axis mean
    poses2 = torch.stack([eye, step, step @ step @ step])
    w = torch.tensor([1.0, 3.0], dtype=torch.float64)
    assert float(consistency_loss(poses2, measured, w)) == pytest.approx(3.0 * (0.5 / 3) / 4.0)
    # a rotation residual of angle a about z: mean((R - I)^2) = 4 (1 - cos a) / 9
    a = 0.05
    rot = se3_exp(torch.tensor([0, 0, a, 0, 0, 0], dtype=torch.float64))
    poses3 = torch.stack([eye, rot @ step])
    val = consistency_loss(poses3, measured[:1], torch.ones(1, dtype=torch.float64))
    assert float(val) == pytest.approx(4 * (1 - np.cos(a)) / 9, rel=1e-9)


@pytest.mark.parametrize("noise", [0.0, 0.02, 0.5])
def test_consistency_derivatives_in_closed_form(noise):
    """The window's L_cons gradient is autograd's; its Gauss-Newton Hessian is autograd's exact Hessian where the
    measurements are met (the dropped second-order terms vanish there) and positive semi-definite everywhere."""
    from rrto_slam.backend.window import _Consistency

    gen = torch.Generator().manual_seed(3)
    rnd = lambda scale: scale * torch.randn(6, generator=gen, dtype=torch.float64)  # noqa: E731
    poses = [torch.eye(4, dtype=torch.float64)]
    for _ in range(4):
        poses.append(se3_exp(rnd(0.05)) @ poses[-1])
    meas = torch.stack([poses[i + 1] @ torch.linalg.inv(poses[i]) @ se3_exp(rnd(noise)) for i in range(4)])
    w = torch.tensor([0.9, 0.2, 0.7, 1.0], dtype=torch.float64)
    base = torch.stack(poses)

    def f(x):
        cur = torch.cat([base[:1], se3_exp(x.reshape(4, 6)) @ base[1:]])
        return 0.3 * consistency_loss(cur, meas, w)

    x0 = torch.zeros(24, dtype=torch.float64)
    grad, hess = _Consistency(meas, w, 0.3, 1e-3).derivatives(poses)
    ref_grad = torch.autograd.functional.jacobian(f, x0)
    assert (grad - ref_grad).abs().max() <= 1e-12 * max(1.0, float(ref_grad.abs().max()))
    assert torch.allclose(hess, hess.T, atol=1e-12) and float(torch.linalg.eigvalsh(hess).min()) > -1e-10
    if noise == 0.0:
        ref_hess = torch.autograd.functional.hessian(f, x0)
        assert (hess - ref_hess).abs().max() <= 1e-10 * float(ref_hess.abs().max())


def test_photometric_only_ignores_the_measurements(window):
    """wj-photo: without weights the consistency term is absent, so wildly wrong measurements change nothing."""
    cam, model, images, depths, gt, noisy, measured, cfg = window
    wrong = [se3_exp(torch.tensor([0.2, 0, 0, 0.3, 0, 0], dtype=torch.float64)) @ m for m in measured]
    a = refine_window(model, cam, images, depths, noisy, measured, None, cfg.window, cfg.tracking)
    b = refine_window(model, cam, images, depths, noisy, wrong, None, cfg.window, cfg.tracking)
    for p, q in zip(a.poses, b.poses):
        assert torch.equal(p, q)


def test_gn_weighs_the_consistency_term_against_the_photometric_one_as_the_paper_does(window):
    """lambda_cons is relative to the paper's L_photo in both solvers: with wrong measurements at c = 1 the GN
    refinement is pulled off the photometric-only result, but the images still decide (lambda_cons = 0.1); at a
    hundred times the weight the measurements decide instead."""
    cam, model, images, depths, gt, noisy, measured, cfg = window
    wrong = [se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.03, 0.0, 0.0], dtype=torch.float64)) @ m for m in measured]
    ones = [1.0, 1.0, 1.0]
    photo = refine_window(model, cam, images, depths, noisy, wrong, None, cfg.window, cfg.tracking)
    paper = refine_window(model, cam, images, depths, noisy, wrong, ones, cfg.window, cfg.tracking)
    heavy_cfg = load_config("default", ["window.lambda_cons=10"]).window
    heavy = refine_window(model, cam, images, depths, noisy, wrong, ones, heavy_cfg, cfg.tracking)
    moved = [float((p - q).abs().max()) for p, q in zip(paper.poses[1:], photo.poses[1:])]
    assert max(moved) > 1e-6
    err_photo, err_paper, err_heavy = (sum(_pose_errors(r.poses[1:], gt[1:])) for r in (photo, paper, heavy))
    assert err_paper < 1.5 * err_photo + 1e-3
    assert err_heavy > 2 * err_paper


def test_a_second_thread_shares_the_poses_and_changes_nothing(window):
    """beside: every other pose's renders and systems on a second thread; the solve is the one-thread solve."""
    from concurrent.futures import ThreadPoolExecutor

    cam, model, images, depths, gt, noisy, measured, cfg = window
    runs = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        for beside in (None, pool):
            runs.append(refine_window(model, cam, images, depths, noisy, measured, [1.0, 0.9, 0.8], cfg.window,
                                      cfg.tracking, median_depth=float(depths[0].median()), beside=beside))
    (one, two) = runs
    assert one.iters == two.iters > 0 and one.loss_after == two.loss_after
    assert all(torch.equal(a, b) for a, b in zip(one.poses, two.poses))


def test_a_settled_pose_is_held_while_the_others_converge(window, monkeypatch):
    """``window.hold_converged``: two of the three free poses start at the truth and one 0.02 off; once a pose's
    accepted step is below the stop it is not rendered again. The solve renders fewer trial poses (11 against 15)
    and ends as close to the truth as the one that renders every pose throughout."""
    from rrto_slam.tracking.pose import AlignmentLevel

    cam, model, images, depths, gt, noisy, measured, cfg = window
    start = [gt[0], gt[1], noisy[2], gt[3]]
    real, counted = AlignmentLevel.trial, []

    def trial(self, *args, **kwargs):
        counted.append(1)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(AlignmentLevel, "trial", trial)
    runs = {}
    for hold in (False, True):
        counted.clear()
        c = load_config("default", [f"window.hold_converged={str(hold).lower()}", "window.gn_iters=[8]"])
        res = refine_window(model, cam, images, depths, start, measured, [1.0, 1.0, 1.0], c.window, c.tracking,
                            median_depth=float(depths[0].median()))
        runs[hold] = (res, len(counted))
    (every, every_trials), (held, held_trials) = runs[False], runs[True]
    assert every.iters > 2 and held_trials < every_trials - 2, (every.iters, every_trials, held.iters, held_trials)
    err_every, err_held = _pose_errors(every.poses[1:], gt[1:]), _pose_errors(held.poses[1:], gt[1:])
    assert all(h < 1.05 * e + 1e-4 for h, e in zip(err_held, err_every)), (err_held, err_every)
    assert err_held[1] < 0.2 * _pose_errors(start[1:], gt[1:])[1]


def test_without_a_depth_term_the_window_holds_no_pose_and_takes_plain_steps(window):
    """On colour alone (monocular input) ``window.hold_converged`` and ``tracking.step_stretch`` leave the solve as it
    was: the same poses to the bit."""
    cam, model, images, depths, gt, noisy, measured, cfg = window
    runs = []
    for sets in (["window.hold_converged=false", "tracking.step_stretch=1"], []):
        c = load_config("default", sets)
        runs.append(refine_window(model, cam, images, [None] * 4, noisy, measured, [1.0, 0.9, 0.8], c.window,
                                  c.tracking, median_depth=float(depths[0].median())))
    assert runs[0].iters == runs[1].iters and all(torch.equal(a, b) for a, b in zip(runs[0].poses, runs[1].poses))


def test_the_window_stops_in_pixels_of_the_image(window, monkeypatch):
    """On an image wider than ``tracking.tol_px_width`` the tracker counts ``tracking.tol_px`` in pixels of one that
    wide; the window refinement stops at ``tol_px`` pixels of the image, where a finer image pays."""
    import rrto_slam.backend.window as window_module
    from rrto_slam.tracking import pixel_tolerance

    cam, model, images, depths, gt, noisy, measured, cfg = window
    cfg = load_config("default", ["tracking.tol_px_width=40"])  # this 80-pixel-wide window as if it were a fine one
    assert pixel_tolerance(cfg.tracking, cam) == pytest.approx(0.1)
    stops, real = [], window_module.level_tolerance

    def recorded(tracking, camera, factor, median_depth, tol_px=None):
        stops.append(tol_px if tol_px is not None else pixel_tolerance(tracking, camera))
        return real(tracking, camera, factor, median_depth, tol_px)

    monkeypatch.setattr(window_module, "level_tolerance", recorded)
    refine_window(model, cam, images, depths, noisy, measured, [1.0, 0.9, 0.8], cfg.window, cfg.tracking,
                  median_depth=float(depths[0].median()))
    assert stops == [cfg.tracking.tol_px] * len(cfg.window.pyramid)


def test_the_window_has_a_depth_weight_of_its_own(tmp_path):
    """``window.lambda_depth_fine`` changes the window refinement alone: the first frame's forward solve (before
    any window) comes out the same, the refined trajectory does not; unset, the window runs with the tracker's."""
    from rrto_slam.data import open_source
    from rrto_slam.pipeline import Tracker, track_sequence
    from rrto_slam.synthetic import write_sequence

    write_sequence(tmp_path / "s", frames=4, width=64, height=48, seed=0, video=False)
    runs = {}
    for name, overrides in (("tracker's", []), ("own", ["window.lambda_depth_fine=0"])):
        cfg = load_config("default", overrides, variant="rrto")
        runs[name] = track_sequence(open_source(tmp_path / "s"), cfg, None, progress=False)
    own, same = runs["own"], runs["tracker's"]
    assert own.rows[1]["tracking_loss"] == same.rows[1]["tracking_loss"]
    assert not np.allclose(own.poses_c2w, same.poses_c2w, atol=1e-9)
    cfg = load_config("default", ["window.lambda_depth_fine=3"])
    src = open_source(tmp_path / "s")
    assert Tracker(src.intrinsics, cfg).backend._window_settings.lambda_depth_fine == 3
    default = load_config("default")
    assert Tracker(src.intrinsics, default).backend._window_settings is default.tracking
