"""Relative pose tracking against a frozen local model (docs/design.md section 1, step 2).

The unknown is ``Delta_{ref->k}``: the pose that maps the reference frame's camera coordinates (where the local
model lives) to frame k's camera coordinates, so rendering the model at ``Delta`` should reproduce frame k.

Two solvers:
- ``adam``: the paper's protocol. ``Delta = exp(xi) Delta_0``, Adam on xi in se(3), photometric loss
  ``(1 - l) L1 + l (1 - SSIM)`` (+ optional depth L1), fixed iteration count.
- ``gn``: coarse-to-fine Levenberg-Marquardt on the same 6 DoF, robust (Huber) least squares on colour
  residuals and, with sensor depth, on the depth of the splat centres against the target depth map. The colour
  Jacobian comes from one forward-mode pass of the CPU compositor (central differences on other backends);
  each pyramid level stops when the update falls below ``tol``. The coarse levels, whose wide basin colour
  provides, weigh depth by ``lambda_depth``; the full-resolution level by ``lambda_depth_fine`` where set, so
  geometry settles the last centimetre once colour has brought the pose into its basin.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from rrto_slam.camera import Intrinsics, smooth_depth
from rrto_slam.config import TrackingConfig
from rrto_slam.devices import HOST, identity_pose, is_host
from rrto_slam.geometry import rotation_angle, se3_exp, so3_exp
from rrto_slam.losses import depth_l1, photometric_loss
from rrto_slam.optim.lm import Linearization, levenberg_marquardt, step_pixels
from rrto_slam.render import GaussianCloud, render, render_pose_jacobian, resolve_backend
from rrto_slam.stopping import stop_point
from rrto_slam.tracking.kernels import depth_residuals, normal_equations_kernel, turned_fits_compiled

Tensor = torch.Tensor
_NO_JAC = np.zeros((0, 0, 3, 6))
_NO_DEPTH_ROWS = np.zeros((1, 0))
_NO_DEPTH_OK = np.zeros(0, np.bool_)


@dataclass
class TrackResult:
    """Outcome of one tracking solve.

    Attributes:
        delta: (4, 4) float64 ``Delta_{ref->k}`` (reference camera -> camera k).
        loss: final photometric loss at full resolution (L1 over covered pixels), for reporting.
        iters: optimiser iterations run (summed over pyramid levels).
        converged: whether every level stopped on its tolerance rather than its cap (always True for adam).
        turned_deg: the turn of the start the gaze search took (0: the given start was kept).
        from_candidate: which of the extra candidate starts (the feature estimate, ...) the solve started from,
            counted from 1; 0 where it started from the given one.
        init_loss: :func:`photometric_fit` at the given start, where the solve rendered it anyway (else None).
    """

    delta: Tensor
    loss: float
    iters: int
    converged: bool
    turned_deg: float = 0.0
    from_candidate: int = 0
    init_loss: float | None = None


def track_pose(model: GaussianCloud, camera: Intrinsics, rgb: Tensor, depth: Tensor | None, init: Tensor,
               cfg: TrackingConfig, backend: str = "auto", median_depth: float = 1.0,
               depth_splats: Tensor | None = None, candidates=(), compiled: bool = True) -> TrackResult:
    """Estimate ``Delta_{ref->k}`` for target image ``rgb`` (H, W, 3) and optional sensor ``depth`` (H, W, 0 =
    invalid), starting from ``init`` (4, 4). ``median_depth`` sets the translation scale of the GN steps.
    ``depth_splats`` (N,) bool: the splats whose centres the GN depth term compares (all when omitted); the
    tracker passes the ones lifted from measured depth, since a hole filled from its neighbours is not geometry.
    ``candidates``: further starts (4, 4) for ``gn`` (:func:`search_start`: one replaces ``init`` where it fits
    better); the ``adam`` protocol starts from ``init`` only. ``compiled``: the host's compiled kernels (render
    projection, cost and depth look-ups) where they apply, else the PyTorch reference code (the same results to
    float rounding, slower)."""
    if cfg.solver == "adam":
        return _track_adam(model, camera, rgb, depth, init, cfg, backend, compiled)
    if cfg.solver == "gn":
        return _track_gn(model, camera, rgb, depth, init, cfg, backend, median_depth, depth_splats, candidates,
                         compiled)
    raise ValueError(f"unknown tracking solver {cfg.solver!r} (choose 'gn' or 'adam')")


def photometric_fit(model: GaussianCloud, camera: Intrinsics, rgb: Tensor, delta: Tensor, backend: str = "auto",
                    min_alpha: float = 0.5, compiled: bool = True) -> float:
    """L1 between the model rendered at ``delta`` and ``rgb`` over the pixels it covers (the reported loss)."""
    return _colour_fit(model, camera, rgb, delta, backend, min_alpha, compiled=compiled)[0]


def _colour_fit(model, camera, target: Tensor, delta: Tensor, backend, min_alpha: float,
                factor: int = 1, compiled: bool = True) -> tuple[float, int]:
    """Mean absolute colour error over the pixels the model covers, render and ``target`` (already pooled)
    area-averaged by ``factor``; and how many pixels that is."""
    with torch.no_grad():
        out = render(model, camera, delta.to(target.dtype), backend=backend, compiled=compiled)
    return _render_fit(out, target, min_alpha, factor)


def _render_fit(out, target: Tensor, min_alpha: float, factor: int) -> tuple[float, int]:
    """:func:`_colour_fit` of a render already made."""
    covered = _pool((out.alpha > min_alpha).to(target.dtype), factor) > 0.999
    return float(photometric_loss(_pool(out.rgb, factor), target, 0.0, covered)), int(covered.sum())


# -- adam (paper protocol) -----------------------------------------------------------------------------------------


def _track_adam(model, camera, rgb, depth, init, cfg: TrackingConfig, backend, compiled: bool) -> TrackResult:
    xi = torch.zeros(6, dtype=rgb.dtype, device=HOST, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=cfg.lr)
    base = init.to(rgb.dtype)
    valid = depth > 0 if depth is not None else None
    for _ in range(cfg.iters):
        stop_point()
        opt.zero_grad(set_to_none=True)
        out = render(model, camera, se3_exp(xi) @ base, backend=backend, compiled=compiled)
        loss = photometric_loss(out.rgb, rgb, cfg.lambda_ssim, compiled=compiled)
        if cfg.lambda_depth > 0 and valid is not None:
            loss = loss + cfg.lambda_depth * depth_l1(out.expected_depth(), depth, valid & (out.alpha > cfg.min_alpha))
        loss.backward()
        opt.step()
    delta = (se3_exp(xi.detach().double()) @ init.double())
    return TrackResult(delta, photometric_fit(model, camera, rgb, delta, backend, cfg.min_alpha, compiled), cfg.iters,
                       True)


# -- coarse-to-fine Levenberg-Marquardt ---------------------------------------------------------------------------


def _huber_weights(r: Tensor, k: float, cutoff: float) -> Tensor:
    """IRLS weights of the truncated Huber kernel: 1 inside k, k/|r| up to ``cutoff``, 0 beyond (outliers)."""
    a = r.abs()
    w = torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))
    return torch.where(a <= cutoff, w, torch.zeros_like(w))


def _huber_cost(r: Tensor, k: float, cutoff: float) -> Tensor:
    """Huber cost, constant beyond ``cutoff``: occlusion edges and disocclusions must not pull the pose."""
    a = r.abs().clamp_max(cutoff)
    return torch.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))


def _pool(img: Tensor, factor: int) -> Tensor:
    """Area-average (H, W[, C]) by ``factor`` (the image is cropped to a multiple of it)."""
    if factor == 1:
        return img
    x = img if img.dim() == 3 else img[..., None]
    x = F.avg_pool2d(x.permute(2, 0, 1)[None], factor)[0].permute(1, 2, 0)
    return x if img.dim() == 3 else x[..., 0]


@dataclass
class Probe:
    """The model rendered once at ``delta`` (full resolution, compositing order ``order``): colour and alpha, with
    ``steps`` also the colour's pose Jacobian (the forward-mode pass of the ``cpu`` compositor; ``None`` on other
    backends, which take central differences) and, with depth, the splat-centre depth residuals at ``delta`` and at
    the twelve central-difference poses (rows 1-12; row 0 alone without ``steps``). Every pyramid level pools its
    residuals and Jacobian from one, so a pose is rendered once however many levels and trial steps look at it."""

    delta: Tensor
    order: Tensor
    rgb: Tensor  # (H, W, 3) float64
    alpha: Tensor  # (H, W)
    rendered_depth: Tensor  # (H, W), accumulated (:class:`~rrto_slam.render.RenderOutput`)
    steps: Tensor | None = None
    jac: Tensor | None = None  # (H, W, 3, 6)
    depth: Tensor | None = None  # (1 or 13, N) residuals
    depth_ok: Tensor | None = None


class AlignmentLevel:
    """One pyramid level. The model is always rendered at full resolution; render and target are then
    area-averaged by the same factor, so a coarse level is a low-passed version of the same cost (rendering the
    splats directly at low resolution would point-sample them and keep the basin of convergence narrow).

    A linearisation's masks are ``(covered pixels, depth splats, compositing order)``; the order is the one of the
    :class:`Probe` it was taken from, and its trial steps render under the same order, so the cost is a smooth
    function of the pose around it. A trial's probe becomes the next linearisation when the step is accepted, so
    a solve keeps the order of its first render throughout."""

    def __init__(self, model, camera: Intrinsics, rgb: Tensor, depth: Tensor | None, factor: int,
                 cfg: TrackingConfig, backend: str, depth_splats: Tensor | None = None, compiled: bool = True):
        self.factor, self.compiled = factor, compiled
        self.camera, self.model, self.cfg, self.backend = camera, model, cfg, backend
        self._fd = None  # (steps, their perturbations)
        self.rgb = _pool(rgb, factor).double()
        self.use_depth = depth is not None and cfg.lambda_depth > 0
        resolved = resolve_backend(backend, model.means.device)
        self.forward_mode = resolved == "cpu"
        # gsplat sorts by the camera depth of each render's own pose and takes no other order; without the frozen
        # order a synthetic pair's solve ends over ten times further off with every depth pixel compared, nine times
        # with the default's (tests/test_device.py), so on gsplat the solves render with the PyTorch reference, on
        # the same device (the other renders stay gsplat's)
        self.render_backend = "torch" if resolved == "gsplat" else backend
        self.host_kernels = is_host(model.means) and compiled  # the compiled cost and depth look-ups
        if self.use_depth:
            # target depth and the splat centres, for bilinear look-ups of the one at the other
            self.target_depth = compared_depth(depth, cfg.depth_edge, camera.width)
            means = model.means.detach().to(torch.float64)
            self.means = means[depth_splats] if depth_splats is not None else means
            if self.host_kernels:
                self.depth_np = np.ascontiguousarray(self.target_depth.numpy())
                self.valid_np = (self.depth_np > 0).astype(np.float64)
                self.means_np = np.ascontiguousarray(self.means.numpy())

    def _perturbations(self, steps: Tensor) -> Tensor:
        """exp(+-steps_i e_i), the twelve central-difference perturbations (12, 4, 4): the same for every probe of a
        solve, so computed once per level and steps."""
        if self._fd is None or not torch.equal(self._fd[0], steps):
            e = torch.diag(steps)
            self._fd = (steps.clone(), se3_exp(torch.cat([e, -e])))
        return self._fd[1]

    def order_at(self, delta: Tensor) -> Tensor:
        """The compositing order at ``delta``: the camera depth of every splat centre."""
        d = delta.to(self.model.means)
        return (self.model.means.detach() @ d[2, :3] + d[2, 3]).detach()

    def probe(self, delta: Tensor, steps: Tensor | None = None, order: Tensor | None = None) -> Probe:
        """Render at ``delta`` under ``order`` (default: the order at ``delta``); with ``steps`` also what a
        linearisation needs (:class:`Probe`)."""
        order = self.order_at(delta) if order is None else order
        jac = None
        with torch.no_grad():
            if steps is not None and self.forward_mode:
                out, jac = render_pose_jacobian(self.model, self.camera, delta.to(self.model.means.dtype),
                                                sort_depths=order, compiled=self.compiled)
            else:
                out = render(self.model, self.camera, delta.to(self.model.means.dtype), backend=self.render_backend,
                             sort_depths=order, compiled=self.compiled)
        probe = Probe(delta, order, out.rgb.double(), out.alpha, out.depth, steps, jac)
        if self.use_depth:
            poses = delta.double()[None]
            if steps is not None:  # the residual at delta and at the twelve central-difference poses, one look-up
                poses = torch.cat([poses, self._perturbations(steps) @ delta.double()])
            probe.depth, probe.depth_ok = self._depth_residuals(poses)
        return probe

    def masks(self, probe: Probe) -> tuple[Tensor, Tensor | None, Tensor]:
        """The masks a linearisation at ``probe`` fixes: pooled pixels the model covers, splats with a valid depth
        look-up, and the probe's compositing order."""
        covered = _pool((probe.alpha > self.cfg.min_alpha).to(torch.float64), self.factor) > 0.999
        return covered, probe.depth_ok[0] if self.use_depth else None, probe.order

    def residuals_at(self, probe: Probe, mask) -> Tensor:
        """Stacked residual vector (colour of the pooled pixels, then depth per splat) of ``probe`` under ``mask``."""
        parts = [((_pool(probe.rgb, self.factor) - self.rgb) * mask[0][..., None]).reshape(-1)]
        if self.use_depth:
            parts.append(probe.depth[0] * mask[1])
        return torch.cat(parts)

    def residuals(self, delta: Tensor, mask=None) -> tuple[Tensor, tuple]:
        """Residual vector at ``delta`` and the masks it used: without ``mask`` those taken at ``delta``; with it
        (a linearisation's) the same pixels, splats and order."""
        probe = self.probe(delta, order=None if mask is None else mask[2])
        mask = self.masks(probe) if mask is None else mask
        return self.residuals_at(probe, mask), mask

    def linearize(self, delta: Tensor, steps: Tensor, probe: Probe | None = None) -> tuple[Tensor, tuple, Tensor]:
        """Residuals, masks and the (n, 6) Jacobian at ``delta`` for a left perturbation [omega, v], from ``probe``
        (a render at ``delta`` taken with ``steps``) where given.

        The colour block comes from one forward-mode pass of the CPU compositor where that backend is in use,
        else from central differences (twelve renders) at the probe's compositing order; the depth block, which
        needs no rendering, always from central differences.
        """
        if probe is None or probe.steps is None:
            probe = self.probe(delta, steps)
        mask = self.masks(probe)
        r = self.residuals_at(probe, mask)
        covered = mask[0]
        if probe.jac is not None:
            h, w = covered.shape
            jac_c = _pool(probe.jac.reshape(*probe.jac.shape[:2], 18), self.factor).reshape(h, w, 3, 6)
            jac_c = (jac_c * covered[..., None, None]).reshape(-1, 6)
        else:
            n_col = covered.numel() * 3
            jac_c = torch.empty(n_col, 6, dtype=torch.float64, device=covered.device)
            for i in range(6):
                # central differences: one-sided ones carry an h/2 curvature term that fine texture makes large
                e = torch.zeros(6, dtype=torch.float64, device=HOST)
                e[i] = steps[i]
                r_plus = self.residuals(se3_exp(e) @ delta, mask)[0][:n_col]
                r_minus = self.residuals(se3_exp(-e) @ delta, mask)[0][:n_col]
                jac_c[:, i] = (r_plus - r_minus) / (2 * float(steps[i]))
        parts_j = [jac_c]
        if self.use_depth:
            jac_d = ((probe.depth[1:7] - probe.depth[7:]) / (2 * probe.steps.to(probe.depth)[:, None])).T
            parts_j.append(jac_d * mask[1][:, None])
        return r, mask, torch.cat(parts_j)

    def _depth_residuals(self, delta: Tensor) -> tuple[Tensor, Tensor]:
        """Per splat: camera-k z of its centre minus the sensor depth where it projects (bilinear).

        Geometry is compared at the splat centres rather than through the composited depth, which alpha
        blending biases towards the nearest of the overlapping splats (by centimetres on slanted surfaces).
        ``delta`` (4, 4) or a batch (B, 4, 4). Returns residuals (N,) or (B, N) in metres and which splats have a
        valid look-up.
        """
        poses = delta.double().reshape(-1, 4, 4)
        if self.host_kernels:
            res, ok = depth_residuals(self.means_np, np.ascontiguousarray(poses.numpy()), self.depth_np,
                                      self.valid_np, self.camera)
            res, ok = torch.from_numpy(res), torch.from_numpy(ok)
        else:
            res, ok = depth_residuals_reference(self.means, poses.to(self.means), self.target_depth, self.camera)
        if delta.dim() == 2:
            return res[0], ok[0]
        return res, ok

    def normal_equations(self, delta: Tensor, steps: Tensor, probe: Probe | None = None) -> Linearization:
        """The robust Gauss-Newton system at ``delta``: cost, ``J^T W r`` and ``J^T W J`` (unnormalised sums, as the
        cost is a mean: the step is the same), with the masks for :meth:`trial`. With the compiled kernels and a
        forward-mode Jacobian, in one pass over the residuals
        (:func:`~rrto_slam.tracking.kernels.normal_equations_kernel`: :meth:`linearize` and :meth:`cost` are its
        reference)."""
        if probe is None or probe.steps is None:
            probe = self.probe(delta, steps)
        if probe.jac is not None and self.compiled:
            mask = self.masks(probe)
            return Linearization(*self._fused(probe, mask, with_jac=True), mask, _per_residual(mask))
        r, mask, jac = self.linearize(delta, steps, probe)
        cost, w = self.cost(r, mask)
        jw = jac * w[:, None]
        return Linearization(cost, (jw.T @ r).to(HOST), (jac.T @ jw).to(HOST),  # the 6 x 6 system: host
                             mask, _per_residual(mask))

    def trial(self, delta: Tensor, mask, steps: Tensor | None = None) -> tuple[float, Probe]:
        """The cost at a trial pose under a linearisation's masks and compositing order, and the trial's probe
        (taken with ``steps``: what the linearisation there needs, should the step be accepted and the solve go
        on)."""
        probe = self.probe(delta, steps, mask[2])
        if self.host_kernels:
            return self._fused(probe, mask, with_jac=False)[0], probe
        return self.cost(self.residuals_at(probe, mask), mask)[0], probe

    def _fused(self, probe: Probe, mask, with_jac: bool) -> tuple[float, Tensor, Tensor]:
        """:meth:`cost` of ``probe`` under ``mask`` (and, ``with_jac``, the normal equations) in one compiled pass."""
        covered, ok, _ = mask
        cfg = self.cfg
        n_col = covered.numel() * 3
        grad, hess = np.zeros(6), np.zeros((6, 6))
        jac = np.ascontiguousarray(probe.jac.reshape(*probe.jac.shape[:2], 3, 6).numpy()) if with_jac else _NO_JAC
        if self.use_depth:
            rows, ok_np = np.ascontiguousarray(probe.depth.numpy()), np.ascontiguousarray(ok.numpy())
            scale = cfg.lambda_depth * n_col / (3 * max(ok.numel(), 1))
            steps = probe.steps.double().numpy() if with_jac else np.ones(6)
        else:
            rows, ok_np, scale, steps = _NO_DEPTH_ROWS, _NO_DEPTH_OK, 0.0, np.ones(6)
        cost = normal_equations_kernel(np.ascontiguousarray(probe.rgb.numpy()), np.ascontiguousarray(self.rgb.numpy()),
                                       np.ascontiguousarray(covered.numpy()), jac, self.factor, cfg.huber_photo,
                                       cfg.cutoff_photo, rows, ok_np, steps, scale, cfg.huber_depth, cfg.cutoff_depth,
                                       grad, hess)
        return float(cost) / n_col, torch.from_numpy(grad), torch.from_numpy(hess)

    def cost(self, r: Tensor, mask) -> tuple[float, Tensor]:
        """Mean robust cost of ``r`` (masked entries are zero) and its IRLS weights.

        Costs are only compared between residuals taken over the same masks: a cost that counted pixels
        entering or leaving the model's coverage would reward poses for the coverage, not the fit.
        """
        n_col = mask[0].numel() * 3
        cfg = self.cfg
        w = torch.empty_like(r)
        c = _huber_cost(r[:n_col], cfg.huber_photo, cfg.cutoff_photo).sum()
        w[:n_col] = _huber_weights(r[:n_col], cfg.huber_photo, cfg.cutoff_photo)
        if self.use_depth:
            # per splat, scaled so a full set of depth residuals weighs like one colour channel per pixel
            scale = cfg.lambda_depth * n_col / (3 * max(mask[1].numel(), 1))
            c = c + scale * _huber_cost(r[n_col:], cfg.huber_depth, cfg.cutoff_depth).sum()
            w[n_col:] = scale * _huber_weights(r[n_col:], cfg.huber_depth, cfg.cutoff_depth)
        return float(c) / n_col, w


def _per_residual(mask) -> float:
    """One over a linearisation's colour residual count: the cost is their mean, ``grad`` and ``hess`` are sums."""
    return 1.0 / (mask[0].numel() * 3)


DEPTH_EDGE_WIDTH = 160  # ``tracking.depth_edge`` is stated for an image this wide (:func:`compared_depth`)


def compared_depth(depth: Tensor, spread: float, width: int = DEPTH_EDGE_WIDTH) -> Tensor:
    """The target depth (float64) the depth term compares splat centres with: 0 (no measurement) where a pixel's 3x3
    neighbourhood is not measured throughout or spreads by more than ``spread`` of its depth (``tracking.depth_edge``;
    0 keeps every measured pixel). ``spread`` is stated for an image ``DEPTH_EDGE_WIDTH`` pixels wide; on a narrower
    one it grows by the ratio, since a slanted surface spreads over a neighbourhood in proportion to the angle its
    pixels see, and on a wider one it stays (a Kinect's depth steps do not shrink with finer pixels: at 640x480 a
    spread scaled down to 0.0125 compared more and tracked worse). A centre whose bilinear look-up touches a pixel
    left out drops out of the term, as it does next to a hole."""
    depth = depth.to(torch.float64)
    if spread <= 0:
        return depth
    x = depth.to(torch.float32)[None, None]
    hi, lo = F.max_pool2d(x, 3, 1, 1)[0, 0], -F.max_pool2d(-x, 3, 1, 1)[0, 0]  # 3x3 extremes, the image's own border
    keep = smooth_depth(lo, hi, spread * max(1.0, DEPTH_EDGE_WIDTH / width))
    return torch.where(keep, depth, torch.zeros_like(depth))


def depth_residuals_reference(means: Tensor, poses: Tensor, depth: Tensor, camera: Intrinsics) -> tuple[Tensor, Tensor]:
    """PyTorch reference of :func:`rrto_slam.tracking.kernels.depth_residuals`: ``means`` (N, 3), ``poses``
    (B, 4, 4), ``depth`` (H, W), all float64; residuals and validity (B, N) through ``grid_sample``."""
    p = means[None] @ poses[:, :3, :3].transpose(1, 2) + poses[:, None, :3, 3]
    z = p[..., 2]
    zs = torch.where(z > 1e-3, z, torch.ones_like(z))
    u = camera.fx * p[..., 0] / zs + camera.cx
    v = camera.fy * p[..., 1] / zs + camera.cy
    # grid_sample's align_corners=True maps -1 / +1 to the centres of the first / last pixel
    grid = torch.stack([2 * u / max(camera.width - 1, 1) - 1, 2 * v / max(camera.height - 1, 1) - 1], -1)
    images = torch.stack([depth, (depth > 0).to(depth.dtype)])[None]
    look = F.grid_sample(images, grid.reshape(1, -1, 1, 2), mode="bilinear", align_corners=True)[0, :, :, 0]
    d, ok = look[0].reshape(z.shape), look[1].reshape(z.shape) > 0.999
    ok &= (z > 1e-3) & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    return torch.where(ok, z - d, torch.zeros_like(z)), ok


def level_config(cfg: TrackingConfig, factor: int) -> TrackingConfig:
    """The settings of the pyramid level that downsamples by ``factor``: the full-resolution one weighs depth by
    ``lambda_depth_fine`` where that is set and the depth term is on (``lambda_depth: 0`` turns it off at every
    level). A pyramid that stops above full resolution (the ``fast`` preset) keeps ``lambda_depth`` throughout:
    at a few dozen pixels across, depth does not settle the pose better than colour."""
    if factor == 1 and cfg.lambda_depth_fine is not None and cfg.lambda_depth > 0:
        return dataclasses.replace(cfg, lambda_depth=cfg.lambda_depth_fine)
    return cfg


def pixel_tolerance(cfg: TrackingConfig, camera: Intrinsics) -> float:
    """The tracker's stop in pixels of the image tracked: ``tol_px``, and on an image wider than ``tol_px_width`` (where
    that is set) ``tol_px`` pixels of an image that wide, so the forward and backward solves of a finer image stop at
    the same image motion as a fraction of the width. Never finer than ``tol_px`` of the image's own pixels: on an
    80-pixel-wide sequence a stop at 0.025 of them ran longer for no better pose. The window refinement keeps
    ``tol_px`` pixels of the image (:func:`~rrto_slam.backend.window.refine_window`)."""
    return camera.pixels_of_width(cfg.tol_px, cfg.tol_px_width)


def level_tolerance(cfg: TrackingConfig, camera: Intrinsics, factor: int, median_depth: float,
                    tol_px: float | None = None):
    """When a pyramid level stops: the step's tangent norm is below ``tol``, or, with ``tol_px``, the image motion it
    causes is below ``tol_px`` pixels of that level (times ``factor`` at full resolution). A coarse level only has to
    bring the pose into the next level's basin; refining it to a hundredth of a full-resolution pixel there is work
    the next level repeats. ``tol_px``: pixels of the image tracked; by default the tracker's
    (:func:`pixel_tolerance`)."""
    focal = max(camera.fx, camera.fy)
    tol_px = pixel_tolerance(cfg, camera) if tol_px is None else tol_px

    def small(step: Tensor) -> bool:
        if float(step.norm()) < cfg.tol:
            return True
        return bool(tol_px) and step_pixels(step, focal, median_depth) < tol_px * factor

    return small


def fresh_finest_order(cfg: TrackingConfig, depth: Tensor | None) -> bool:
    """Whether the full-resolution (last) pyramid level starts from a render of its own, in the compositing order
    at its starting pose (``cfg.fresh_finest_order``; by default where the solve has no depth term), rather than
    from the coarser levels' last trial render, whose order is the solve start's. The coarse levels only bring the
    pose into the basin; the last one sets it."""
    if cfg.fresh_finest_order is not None:
        return cfg.fresh_finest_order
    return depth is None or cfg.lambda_depth <= 0


def fd_steps(cfg: TrackingConfig, median_depth: float) -> Tensor:
    """Finite-difference steps [omega x3, v x3] of the Jacobians; translation relative to the scene depth."""
    return torch.tensor([cfg.fd_step_rot] * 3 + [cfg.fd_step_trans * max(median_depth, 1e-3)] * 3,
                        dtype=torch.float64, device=HOST)


def turned_starts(init: Tensor, angles_deg, roll_deg=()) -> list[Tensor]:
    """``init`` turned about the camera centre by every (yaw, pitch) in {0, +-a for a in angles_deg}^2 but (0, 0),
    then by each roll +-r about the optical axis for r in ``roll_deg``: ``R @ init``, the camera's position kept."""
    values = sorted({0.0, *(float(s) * a for a in angles_deg for s in (1, -1))})
    turns = [(pitch, yaw, 0.0) for yaw in values for pitch in values if (yaw, pitch) != (0.0, 0.0)]
    turns += [(0.0, 0.0, float(s) * r) for r in roll_deg for s in (1, -1)]
    starts = []
    for angles in turns:
        turn = identity_pose()
        turn[:3, :3] = so3_exp(torch.tensor(np.radians(angles), dtype=torch.float64, device=HOST))
        starts.append(turn @ init)
    return starts


def search_start(model, camera, rgb: Tensor, init: Tensor, cfg: TrackingConfig, backend,
                 candidates=(), compiled: bool = True) -> tuple[Tensor, float, int, float | None]:
    """The start for the pyramid. First the base: ``init``, or the candidate start (e.g. the feature estimate)
    whose colour fit at the coarsest level is better than every other; then the base, or its turned start
    (:func:`turned_starts`) whose fit beats it by ``cfg.start_search_margin`` and every other turned start.
    Returns the start, its turn from the base in degrees, which candidate the base is (from 1; 0: ``init``), and
    the full-resolution fit at ``init`` (:func:`photometric_fit`; ``None`` where nothing was rendered).

    The turned starts are first scored from the one render at the base (:func:`turned_fits`: a turn about the
    camera centre moves the image by a homography); the ``SEARCH_RESCORE`` best of them are then scored from
    renders of their own, which decide: the decision 24 renders would take whenever that start ranks in the
    warped top three (a warped fit misses only what turns into view from outside the render). A turned start whose
    warped fit is more than ``WARP_TOLERANCE`` above the bar cannot pass it and is not rendered: on smooth motion
    none is, and the search costs no render beyond the base's."""
    init = init.double()
    if not cfg.start_search_deg and not len(candidates):
        return init, 0.0, False, None
    factor = max(cfg.pyramid)
    target = _pool(rgb, factor)

    def fit(loss_covered: tuple[float, int]) -> float:  # a start that covers no pixel fits nothing
        return loss_covered[0] if loss_covered[1] else float("inf")

    best, at_best, best_fit, from_candidate, init_loss = init, None, float("inf"), 0, None
    for i, start in enumerate([init, *(c.double() for c in candidates)]):
        with torch.no_grad():
            out = render(model, camera, start.to(target.dtype), backend=backend, compiled=compiled)
        f = fit(_render_fit(out, target, cfg.min_alpha, factor))
        if i == 0:
            init_loss = _render_fit(out, rgb, cfg.min_alpha, 1)[0]
        if i == 0 or f < best_fit:
            best, at_best, best_fit, from_candidate = start, out, f, i
    if not cfg.start_search_deg:
        return best, 0.0, from_candidate, init_loss
    base = best
    cands = turned_starts(base, cfg.start_search_deg, cfg.start_search_roll_deg)
    turns = torch.stack([c[:3, :3] @ base[:3, :3].T for c in cands])
    warped = turned_fits(at_best, camera, target, turns, factor, cfg.min_alpha, compiled)
    bar = (1 - cfg.start_search_margin) * best_fit
    for i in torch.argsort(warped, stable=True)[:SEARCH_RESCORE].tolist():
        if not warped[i] < (1 + WARP_TOLERANCE) * bar:
            break  # sorted: no later one can pass either
        f = fit(_colour_fit(model, camera, target, cands[i], backend, cfg.min_alpha, factor, compiled))
        if f < bar and f < best_fit:
            best, best_fit = cands[i], f
    if best is base:
        return base, 0.0, from_candidate, init_loss
    turned = float(np.degrees(rotation_angle((best[:3, :3] @ base[:3, :3].T).numpy())))
    return best, turned, from_candidate, init_loss


SEARCH_RESCORE = 3  # turned starts re-scored from their own renders after the warped pre-selection
# relative error of a warped fit against the turned start's own render, at most (an 8-degree turn at 80x60, where a
# tenth of the view comes in from outside the render; tests/test_kernels.py, test_warped_turn_fits_match_rendered_ones)
WARP_TOLERANCE = 0.15


def turned_fits(out, camera: Intrinsics, target: Tensor, turns: Tensor, factor: int, min_alpha: float,
                compiled: bool = True) -> Tensor:
    """Colour fit (as :func:`_colour_fit`: mean absolute error over the covered pixels; inf where none is) of the
    model seen from ``turns[i] @ pose`` for each rotation ``turns`` (B, 3, 3) about the camera centre, against
    ``target`` (pooled by ``factor``), from its render ``out`` at ``pose`` resampled by the homography
    ``K R^T K^-1``. Splat shapes change with a turn only to second order, so for a few degrees this is the render at
    the turned pose."""
    h, w = camera.height, camera.width
    k = torch.tensor([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], dtype=torch.float64,
                     device=HOST)
    homographies = k @ turns.to(torch.float64).transpose(1, 2) @ torch.linalg.inv(k)
    if compiled and is_host(out.rgb):  # one compiled pass of the same samples, pooling and fit as below
        image = torch.cat([out.rgb, out.alpha[..., None]], -1).to(torch.float64)
        return torch.from_numpy(turned_fits_compiled(np.ascontiguousarray(image.numpy()), homographies.numpy(),
                                                     np.ascontiguousarray(target.to(torch.float64).numpy()), factor,
                                                     float(min_alpha)))
    dev = out.rgb.device
    homographies = homographies.to(dev)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=dev),
                            torch.arange(w, dtype=torch.float64, device=dev), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)  # (HW, 3) pixel centres of the turned view
    # a pixel of the turned view looks along R^T K^-1 x' in the rendered view's camera
    src = pix @ homographies.transpose(1, 2)  # (B, HW, 3)
    z = src[..., 2]
    ahead = z > 1e-6
    uv = src[..., :2] / torch.where(ahead, z, torch.ones_like(z))[..., None]
    grid = torch.stack([2 * uv[..., 0] / max(w - 1, 1) - 1, 2 * uv[..., 1] / max(h - 1, 1) - 1], -1)
    grid = torch.where(ahead[..., None], grid, torch.full_like(grid, -2.0)).reshape(-1, h, w, 2)
    image = torch.cat([out.rgb, out.alpha[..., None]], -1).permute(2, 0, 1)[None].to(grid.dtype)
    warped = F.grid_sample(image.expand(len(turns), -1, -1, -1), grid, mode="bilinear", align_corners=True)
    rgb_w = warped[:, :3]
    covered = (warped[:, 3:] > min_alpha).to(grid.dtype)
    if factor > 1:
        rgb_w, covered = F.avg_pool2d(rgb_w, factor), F.avg_pool2d(covered, factor)
    covered = covered[:, 0] > 0.999  # a pooled pixel counts when all its pixels are covered
    err = ((rgb_w.permute(0, 2, 3, 1) - target.to(grid.dtype)).abs().mean(-1) * covered).sum((1, 2))
    n = covered.sum((1, 2))
    return torch.where(n > 0, err / n.clamp_min(1), torch.full_like(err, float("inf")))


def _track_gn(model, camera, rgb, depth, init, cfg: TrackingConfig, backend, median_depth,
              depth_splats=None, candidates=(), compiled: bool = True) -> TrackResult:
    delta, turned, from_candidate, init_loss = search_start(model, camera, rgb, init, cfg, backend, candidates,
                                                            compiled)
    steps = fd_steps(cfg, median_depth)
    total_iters = 0
    converged = True
    kept = None  # the render at the current pose, handed from level to level (but to a fresh finest level)
    levels = list(zip(cfg.pyramid, cfg.gn_iters))
    fresh = fresh_finest_order(cfg, depth) and len(levels) > 1
    for i, (factor, cap) in enumerate(levels):
        level = AlignmentLevel(model, camera, rgb, depth, factor, level_config(cfg, factor), backend, depth_splats,
                               compiled)
        res = levenberg_marquardt(delta, lambda d, probe, lvl=level: lvl.normal_equations(d, steps, probe),
                                  lambda d, lin, full, lvl=level: lvl.trial(d, lin.aux, steps if full else None),
                                  lambda d, step: se3_exp(step) @ d, level_tolerance(cfg, camera, factor, median_depth),
                                  cap, cfg.lm_lambda, kept=None if fresh and i == len(levels) - 1 else kept,
                                  full_last=i < len(levels) - (2 if fresh else 1),
                                  stretch=cfg.step_stretch if level.use_depth else 1.0)
        delta, kept = res.x, res.kept
        total_iters += res.iters
        converged &= res.converged
    if kept is not None:  # the render at the final pose (the last trial's): the reported loss needs no other
        covered = kept.alpha > cfg.min_alpha
        loss = float(photometric_loss(kept.rgb, rgb.double(), 0.0, covered))
    else:
        loss = photometric_fit(model, camera, rgb, delta, backend, cfg.min_alpha, compiled)
    return TrackResult(delta, loss, total_iters, converged, turned, from_candidate, init_loss)
