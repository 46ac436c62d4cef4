"""The compiled kernels against their PyTorch references, and the solver settings that cut iterations."""

import math

import numpy as np
import pytest
import torch
from test_render import CAM, random_cloud

from rrto_slam.config import load_config
from rrto_slam.data import open_source
from rrto_slam.geometry import se3_exp
from rrto_slam.render import project, render
from rrto_slam.render.projection_cpu import project_cpu
from rrto_slam.tracking import build_local_model, track_pose

POSE = se3_exp(torch.tensor([0.02, -0.01, 0.03, 0.05, -0.02, 0.1]))


@pytest.mark.parametrize("seed, sh", [(0, False), (1, False), (2, True)])
def test_compiled_projection_matches_the_pytorch_projection(seed, sh):
    cloud = random_cloud(400, seed, sh=sh)
    ref, out = project(cloud, CAM, POSE), project_cpu(cloud, CAM, POSE)
    assert len(ref.index) > 300 and torch.equal(ref.index, out.index)
    assert torch.equal(ref.radii, out.radii)
    for name in ("means2d", "conics", "depths", "opacities", "colors"):
        a, b = getattr(ref, name).double(), getattr(out, name)
        assert (a - b).abs().max() <= 1e-5 * max(1.0, float(a.abs().max())), name


@pytest.mark.parametrize("seed, sh", [(0, False), (1, False), (2, True)])
def test_compiled_projection_gradients_match_autograd(seed, sh):
    """Every Gaussian parameter's gradient through a full render (colour, depth and alpha terms), compiled against
    the PyTorch projection; with SH colours the means train through the PyTorch path, so they are left out."""
    gen = torch.Generator().manual_seed(seed + 100)
    weights = (torch.rand(48, 64, 3, generator=gen), torch.rand(48, 64, generator=gen),
               torch.rand(48, 64, generator=gen))
    grads = {}
    for compiled in (False, True):
        cloud = random_cloud(400, seed, sh=sh)
        names = tuple(k for k in cloud.tensors() if not (sh and k == "means"))
        cloud.requires_grad_(True, names=names)
        out = render(cloud, CAM, POSE, backend="cpu", compiled=compiled)
        loss = (out.rgb * weights[0]).sum() + (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
        loss.backward()
        grads[compiled] = {k: getattr(cloud, k).grad for k in names}
    for name, g in grads[False].items():
        rel = (g - grads[True][name]).norm() / g.norm()
        assert g.norm() > 0 and rel <= 1e-5, (name, float(rel))


def test_pose_gradients_take_the_pytorch_projection():
    xi = torch.zeros(6, requires_grad=True)
    cloud = random_cloud(200, 4)
    out = render(cloud, CAM, se3_exp(xi) @ POSE, backend="cpu")
    out.rgb.sum().backward()
    assert xi.grad is not None and xi.grad.abs().sum() > 0


def test_renders_keep_pytorch_single_threaded():
    """Numba's OpenMP layer shares libgomp with PyTorch; a kernel launch must not leave PyTorch on its thread count."""
    render(random_cloud(100, 0), CAM, POSE, backend="cpu")
    assert torch.get_num_threads() == 1


def _depth_level(synth, compiled: bool):
    from rrto_slam.tracking.pose import AlignmentLevel, fd_steps

    src = open_source(synth)
    f0, f1 = src[0], src[1]
    cfg = load_config("default").tracking
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), src.intrinsics,
                           load_config("default").local)
    level = AlignmentLevel(lm.cloud, src.intrinsics, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), 1,
                           cfg, "cpu", compiled=compiled)
    delta = torch.from_numpy(np.linalg.inv(f1.pose_c2w) @ f0.pose_c2w)
    return level.linearize(delta, fd_steps(cfg, lm.median_depth)), level._depth_residuals(delta)


def test_compiled_depth_lookups_match_grid_sample(synth_smooth):
    (r_c, mask_c, jac_c), (d_c, ok_c) = _depth_level(synth_smooth, True)
    (r_t, mask_t, jac_t), (d_t, ok_t) = _depth_level(synth_smooth, False)
    assert ok_c.sum() > 1000 and torch.equal(ok_c, ok_t) and torch.equal(mask_c[1], mask_t[1])
    assert (d_c - d_t).abs().max() < 1e-9
    n_col = mask_c[0].numel() * 3  # colour residuals first (the reference projects in float32), then depth
    assert (r_c[n_col:] - r_t[n_col:]).abs().max() < 1e-9 and (r_c - r_t).abs().max() < 1e-5
    assert (jac_c[n_col:] - jac_t[n_col:]).abs().max() <= 1e-6 * jac_t[n_col:].abs().max()


@pytest.mark.parametrize("factor, lambda_depth", [(1, 10.0), (2, 10.0), (4, 0.0)])
def test_fused_normal_equations_match_the_pytorch_ones(synth_smooth, factor, lambda_depth):
    """The robust Gauss-Newton system and the trial cost in one compiled pass: the cost, J^T W r and J^T W J that
    ``linearize`` and ``cost`` build with PyTorch from the same render, at every pyramid factor, with and without
    the depth term; off the frame's pose, so that residuals fall in the Huber and the cut-off ranges."""
    import dataclasses

    from rrto_slam.tracking.pose import AlignmentLevel, fd_steps

    src = open_source(synth_smooth)
    f0, f1 = src[0], src[1]
    cfg = dataclasses.replace(load_config("default").tracking, lambda_depth=lambda_depth)
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), src.intrinsics,
                           load_config("default").local)
    level = AlignmentLevel(lm.cloud, src.intrinsics, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), factor,
                           cfg, "cpu")
    delta = se3_exp(torch.tensor([0.04, -0.05, 0.02, 0.06, 0.03, -0.05], dtype=torch.float64)) @ torch.from_numpy(
        np.linalg.inv(f1.pose_c2w) @ f0.pose_c2w)
    steps = fd_steps(cfg, lm.median_depth)
    fused = level.normal_equations(delta, steps)
    r, mask, jac = level.linearize(delta, steps, level.probe(delta, steps))
    cost, w = level.cost(r, mask)
    n_col = mask[0].numel() * 3
    weights = w[:n_col][r[:n_col] != 0]
    assert ((weights > 0) & (weights < 1)).any() and (weights == 0).any()  # Huber and cut-off ranges both met
    assert abs(fused.cost - cost) <= 1e-12 * cost
    assert (fused.grad - (jac * w[:, None]).T @ r).abs().max() <= 1e-10 * fused.grad.abs().max()
    ref_hess = jac.T @ (jac * w[:, None])
    assert (fused.hess - ref_hess).abs().max() <= 1e-10 * ref_hess.abs().max()
    moved = se3_exp(torch.tensor([0.0, 0.01, 0.0, 0.0, 0.0, 0.01], dtype=torch.float64)) @ delta
    trial, probe = level.trial(moved, fused.aux)
    ref_trial = level.cost(level.residuals_at(probe, fused.aux), fused.aux)[0]
    assert abs(trial - ref_trial) <= 1e-12 * ref_trial

def test_reference_kernels_switch():
    cloud = random_cloud(100, 1)
    with torch.no_grad():
        ref = render(cloud, CAM, POSE, backend="cpu", compiled=False)
        fast = render(cloud, CAM, POSE, backend="cpu")
    assert ref.splats.means2d.dtype == torch.float32  # the PyTorch projection, in the cloud's dtype
    assert fast.splats.means2d.dtype == torch.float64  # the compiled projection works in float64



def test_a_tracker_told_no_compiled_kernels_runs_none(seq, tmp_path, monkeypatch):
    """The kernel choice is each run's own argument (``compiled_kernels`` in its config), not a process-wide switch:
    a run with it off calls no compiled projection, SSIM or map update, and one with it on, run after it in the
    same process, calls them again."""
    import rrto_slam.losses as losses
    import rrto_slam.optim.adam as adam
    import rrto_slam.render as render_mod
    from rrto_slam.api import track

    calls = []

    def counted(module, name):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, **k: calls.append(name) or real(*a, **k))

    counted(render_mod, "project_cpu")
    counted(losses, "ssim_map_cpu")
    counted(adam, "adam_update")
    fast = ["mapping.replay_iters=2"]
    track(seq, tmp_path / "reference", overrides=["compiled_kernels=false", *fast], max_frames=3, progress=False)
    assert calls == []
    track(seq, tmp_path / "compiled", overrides=fast, max_frames=3, progress=False)
    assert {"project_cpu", "ssim_map_cpu", "adam_update"} <= set(calls), sorted(set(calls))

def test_levenberg_marquardt_core_solves_a_least_squares_problem():
    """The shared core converges, and linearises each accepted point from its trial evaluation: one evaluation of
    the residual per trial, none again for the linearisation, and the final small step's trial without the
    Jacobian."""
    from rrto_slam.optim.lm import Linearization, levenberg_marquardt

    target = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    calls = {"fresh": 0, "full": 0, "cheap": 0}

    def residual(x):  # a mildly non-linear least-squares problem with its minimum at target
        return torch.cat([x - target, 0.1 * (x - target) ** 2])

    def linearize(x, kept):
        if kept is None or kept[1] is None:
            calls["fresh"] += 1
            kept = (residual(x), torch.autograd.functional.jacobian(residual, x))
        r, jac = kept
        return Linearization(0.5 * float(r @ r), jac.T @ r, jac.T @ jac)

    def evaluate(x, lin, full):
        calls["full" if full else "cheap"] += 1
        r = residual(x)
        return 0.5 * float(r @ r), (r, torch.autograd.functional.jacobian(residual, x) if full else None)

    res = levenberg_marquardt(torch.zeros(3, dtype=torch.float64), linearize, evaluate, lambda x, s: x + s,
                              lambda s: float(s.norm()) < 1e-10, 50, 1e-3)
    assert res.converged and res.iters < 20 and torch.allclose(res.x, target, atol=1e-8)
    assert calls["fresh"] == 1 and calls["cheap"] == 1 and calls["full"] == res.iters - 1
    assert res.kept is not None and torch.equal(res.kept[0], residual(res.x))


def test_stretched_steps_converge_where_the_hessian_overstates_the_curvature():
    """``stretch``: on a quadratic whose Gauss-Newton model counts twice its curvature (each damped step goes half
    the way), the cost at the accepted step says how much longer the next may be; the solve reaches the same
    minimum in under half the iterations, and with ``stretch`` 1 the steps are the plain ones."""
    from rrto_slam.optim.lm import Linearization, levenberg_marquardt, stretch_after

    a = torch.tensor([[2.0, 0.3, 0.0], [0.0, 1.0, 0.2], [0.1, 0.0, 0.5]], dtype=torch.float64)
    target = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)

    def cost(x):
        r = a @ (x - target)
        return 0.5 * float(r @ r)

    def linearize(x, kept):
        r = a @ (x - target)
        return Linearization(cost(x), a.T @ r, 2 * a.T @ a)  # twice the true curvature

    def solve(stretch):
        return levenberg_marquardt(torch.zeros(3, dtype=torch.float64), linearize, lambda x, lin, full: (cost(x), None),
                                   lambda x, s: x + s, lambda s: float(s.norm()) < 1e-9, 100, 1e-9, stretch=stretch)

    plain, stretched = solve(1.0), solve(2.0)
    assert plain.converged and stretched.converged
    assert torch.allclose(plain.x, target, atol=1e-7) and torch.allclose(stretched.x, target, atol=1e-7)
    assert stretched.iters < plain.iters / 2, (stretched.iters, plain.iters)
    # the rule itself: half the way along the exact direction says "twice as long", capped by ``stretch``
    lin = linearize(torch.zeros(3, dtype=torch.float64), None)
    half = -0.5 * torch.linalg.solve(a.T @ a, lin.grad)
    assert stretch_after(lin, half, cost(half), 1.0, 3.0) == pytest.approx(2.0)
    assert stretch_after(lin, half, cost(half), 1.0, 1.5) == 1.5
    assert stretch_after(lin, 2 * half, cost(2 * half), 2.0, 3.0) == pytest.approx(2.0)  # the minimum: keep going


def test_pixel_tolerance_cuts_iterations_not_accuracy(synth_smooth):
    """``tracking.tol_px`` stops a level once its steps move the image by a twentieth of a pixel: on three synthetic
    pairs about half the iterations, and the same error against the exact poses."""
    from test_tracking import _errors, _pair

    iters = {0.0: 0, 0.05: 0}
    errors = {0.0: np.zeros(2), 0.05: np.zeros(2)}
    for k in (0, 2, 4):
        cam, f0, f1, gt = _pair(synth_smooth, k)
        lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam,
                               load_config("default").local)
        for tol_px in iters:
            cfg = load_config("default", [f"tracking.tol_px={tol_px}"]).tracking
            res = track_pose(lm.cloud, cam, torch.from_numpy(f1.rgb), torch.from_numpy(f1.depth), torch.eye(4), cfg,
                             median_depth=lm.median_depth, depth_splats=lm.measured)
            iters[tol_px] += res.iters
            errors[tol_px] += _errors(res.delta, gt)
    assert iters[0.05] < 0.7 * iters[0.0], iters
    (t_full, r_full), (t_px, r_px) = errors[0.0], errors[0.05]
    assert t_px <= 1.15 * t_full and r_px <= 1.15 * r_full, errors


def _turn(px: float, cam) -> torch.Tensor:
    """A pose step turning the gaze by ``px`` pixels of ``cam``."""
    return torch.tensor([px / cam.fx, 0, 0, 0, 0, 0], dtype=torch.float64)


def test_the_pixel_tolerance_is_counted_at_its_width():
    """``tracking.tol_px_width``: on a wider image the tracker's stop is 0.05 pixels of a 160-pixel-wide one, the same
    image motion as a fraction of the width (0.2 pixels at 640), at full resolution and times the factor at a coarse
    level; never finer than 0.05 of the image's own pixels (at 80 wide); without it, and in the window's stop,
    pixels of the image tracked."""
    import dataclasses

    from rrto_slam.camera import Intrinsics
    from rrto_slam.tracking import level_tolerance, pixel_tolerance

    cfg = load_config("default").tracking
    assert (cfg.tol_px, cfg.tol_px_width) == (0.05, 160)
    for width, tol in ((160, 0.05), (640, 0.2), (320, 0.1), (80, 0.05)):
        cam = Intrinsics(0.9 * width, 0.9 * width, width / 2, 0.375 * width, width, width * 3 // 4)
        assert pixel_tolerance(cfg, cam) == pytest.approx(tol)
        for factor in (1, 4):
            small = level_tolerance(cfg, cam, factor, 2.0)
            assert small(_turn(0.9 * tol * factor, cam)) and not small(_turn(1.1 * tol * factor, cam)), (width, factor)
        window_stop = level_tolerance(cfg, cam, 1, 2.0, tol_px=cfg.tol_px)  # the window's: pixels of the image
        assert window_stop(_turn(0.9 * 0.05, cam)) and not window_stop(_turn(1.1 * 0.05, cam))
    cam = Intrinsics(576.0, 576.0, 320.0, 240.0, 640, 480)
    assert pixel_tolerance(dataclasses.replace(cfg, tol_px_width=0), cam) == 0.05


def test_warped_turn_fits_match_rendered_ones(synth_smooth):
    """The gaze search's pre-selection: the fit of a turned start from one warped render is the fit of its own render
    to within a few percent, so the ranking the re-scoring starts from is the right one."""
    from rrto_slam.tracking.pose import SEARCH_RESCORE, WARP_TOLERANCE, _colour_fit, _pool, turned_fits, turned_starts

    src = open_source(synth_smooth)
    f0, f1 = src[0], src[1]
    cam = src.intrinsics
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), cam, load_config("default").local)
    init = torch.eye(4, dtype=torch.float64)
    cands = turned_starts(init, [4.0, 8.0])
    target = _pool(torch.from_numpy(f1.rgb), 4)
    exact = torch.tensor([_colour_fit(lm.cloud, cam, target, c, "cpu", 0.5, 4)[0] for c in cands])
    with torch.no_grad():
        at_init = render(lm.cloud, cam, init.float(), backend="cpu")
    warped = turned_fits(at_init, cam, target, torch.stack([c[:3, :3] for c in cands]), 4, 0.5)
    # at 80x60 an 8-degree turn brings a tenth of the view in from outside the render: fits agree to ~10 % there,
    # and the best turned start is among the warped pre-selection that gets rendered
    assert ((warped - exact).abs() / exact).max() < WARP_TOLERANCE
    assert int(torch.argmin(exact)) in torch.argsort(warped)[:SEARCH_RESCORE].tolist()



@pytest.mark.parametrize("factor", [1, 2, 4])
def test_compiled_turned_fits_match_the_pytorch_ones(synth_smooth, factor):
    """The gaze search's warped fits in one compiled pass: grid_sample's bilinear samples (zero outside the image
    and behind the camera), the pooling and the covered-pixel fit of the PyTorch code, to 1e-12; turns up to 100
    degrees, so that part of a view falls outside the render and part behind the camera."""
    from rrto_slam.geometry import so3_exp
    from rrto_slam.tracking.pose import _pool, turned_fits

    src = open_source(synth_smooth)
    f0, f1 = src[0], src[1]
    lm = build_local_model(torch.from_numpy(f0.rgb), torch.from_numpy(f0.depth), src.intrinsics,
                           load_config("default").local)
    with torch.no_grad():
        at = render(lm.cloud, src.intrinsics, torch.eye(4), backend="cpu")
    axes = torch.tensor([[0, 1, 0], [1, 0, 0], [0.3, 1, 0.2], [0, 0, 1], [1, 1, 0]], dtype=torch.float64)
    turns = torch.stack([so3_exp(torch.nn.functional.normalize(a, dim=0) * math.radians(deg))
                         for a in axes for deg in (-8, 3, 30, 100)])
    target = _pool(torch.from_numpy(f1.rgb), factor)
    fits = {}
    for on in (False, True):
        fits[on] = turned_fits(at, src.intrinsics, target, turns, factor, 0.5, compiled=on)
    assert torch.isfinite(fits[False]).sum() >= len(turns) // 2 and torch.isinf(fits[False]).any()
    assert torch.equal(torch.isinf(fits[True]), torch.isinf(fits[False]))
    finite = torch.isfinite(fits[False])
    assert (fits[True][finite] - fits[False][finite]).abs().max() < 1e-12

def test_compiled_pose_tangents_match_the_pytorch_ones():
    from rrto_slam.render import _pose_tangents_reference
    from rrto_slam.render.projection_cpu import pose_tangents

    cloud = random_cloud(300, 6)
    index = project_cpu(cloud, CAM, POSE).index
    ref = _pose_tangents_reference(cloud, CAM, POSE, index)
    out = torch.from_numpy(pose_tangents(cloud, CAM, POSE, index)).reshape(-1, 2, 6)
    assert len(index) > 200 and (ref - out).abs().max() <= 1e-4 * ref.abs().max()


def test_compiled_local_fit_takes_the_autograd_steps(synth_smooth):
    """The local model's fit on the kernels directly: step for step the parameters of the autograd loop (float64
    Adam against PyTorch's float32), and the same stop with the same reported PSNR, at the cap and at the target."""
    import dataclasses

    from rrto_slam.render.gaussians import lift_rgbd
    from rrto_slam.tracking.local_model import _fit_autograd, _fit_compiled

    src = open_source(synth_smooth)
    frame, cam = src[0], src.intrinsics
    rgb, depth = torch.from_numpy(frame.rgb), torch.from_numpy(frame.depth)
    for overrides in ({"psnr_target": 99.0, "max_iters": 6}, {"psnr_target": 30.0, "max_iters": 100}):
        cfg = dataclasses.replace(load_config("default").local, **overrides)
        start = [lift_rgbd(rgb, depth, cam, opacity=cfg.opacity, scale_factor=cfg.scale_factor) for _ in range(2)]
        ref, ref_iters, ref_quality = _fit_autograd(start[0], rgb, cam, cfg, "cpu")
        out, iters, quality = _fit_compiled(start[1], rgb, cam, cfg)
        assert iters == ref_iters and 0 < iters <= cfg.max_iters
        assert quality == pytest.approx(ref_quality, abs=1e-4)
        for name in ("colors", "opacity_logits", "log_scales"):
            assert (getattr(out, name) - getattr(ref, name)).abs().max() < 1e-5, name
            assert getattr(out, name).dtype == getattr(ref, name).dtype


@pytest.mark.parametrize("seed", [0, 1])
def test_frozen_geometry_projection_is_the_projection_to_the_bit(seed):
    """The local fit's projection with centres, rotations and pose computed once: the same rows as the full
    projection and the same scale and opacity gradients, bit for bit, at the identity and at a pose."""
    from rrto_slam.render.projection_cpu import (
        _f64,
        frozen_geometry,
        project_arrays,
        project_backward_arrays,
        project_frozen,
        project_frozen_backward,
    )

    cloud = random_cloud(400, seed)
    arrays = [_f64(cloud.means), _f64(cloud.quats), _f64(cloud.log_scales), _f64(cloud.opacity_logits)]
    for pose in (np.eye(4), _f64(POSE)):
        ref = project_arrays(*arrays, pose, CAM)
        geo = frozen_geometry(arrays[0], arrays[1], pose, CAM)
        out = project_frozen(geo, arrays[2], arrays[3], CAM)
        kept = ref[:, 8] > 0.5
        assert 300 < kept.sum() < len(kept)  # some Gaussians fall outside: the selection is compared too
        assert np.array_equal(ref[:, 8], out[:, 8]) and np.array_equal(ref[kept], out[kept])
        index = np.flatnonzero(kept)
        g = np.random.default_rng(seed).standard_normal((len(index), 7))
        _, _, g_scales, g_logits = project_backward_arrays(*arrays, pose, CAM, index, g)
        f_scales, f_logits = project_frozen_backward(geo, arrays[2], arrays[3], index, g)
        assert np.array_equal(g_scales, f_scales) and np.array_equal(g_logits, f_logits)


@pytest.mark.parametrize("fast_scales", [False, True])
def test_local_fit_reuses_its_bins_and_changes_nothing(synth_smooth, monkeypatch, fast_scales):
    """Binned once, the local fit gives the parameters of binning at every step, to the bit; with scales fitted fast,
    splats outgrow their bins during the fit, which must bin them again."""
    import dataclasses

    from rrto_slam.render.gaussians import lift_rgbd
    from rrto_slam.tracking import local_model

    src = open_source(synth_smooth)
    frame, cam = src[0], src.intrinsics
    rgb, depth = torch.from_numpy(frame.rgb), torch.from_numpy(frame.depth)
    cfg = load_config("default").local
    if fast_scales:  # footprints grow past their bins
        cfg = dataclasses.replace(cfg, lr_scale=0.1, psnr_target=99.0, max_iters=12)
    binnings = []
    bin_splats = local_model.bin_splats
    monkeypatch.setattr(local_model, "bin_splats", lambda *a: binnings.append(1) or bin_splats(*a))

    def fit():
        binnings.clear()
        cloud = lift_rgbd(rgb, depth, cam, opacity=cfg.opacity, scale_factor=cfg.scale_factor)
        return local_model._fit_compiled(cloud, rgb, cam, cfg), len(binnings)

    (reused, iters, quality), n_reused = fit()
    monkeypatch.setattr(local_model, "_stale_bins", lambda *a: True)
    (fresh, fresh_iters, fresh_quality), n_fresh = fit()
    assert iters > 5 and n_fresh == iters  # one render per step
    assert 1 < n_reused < n_fresh if fast_scales else n_reused < n_fresh / 2
    assert iters == fresh_iters and quality == fresh_quality
    for name in local_model.FITTED:
        assert torch.equal(getattr(reused, name), getattr(fresh, name)), name
