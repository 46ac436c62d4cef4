"""Retrospective window refinement with frozen geometry (docs/design.md section 1, step 6, photometric part).

The poses ``P_s .. P_e`` of the last |W| frames are refined against the frozen global Gaussian model; the anchor
``P_s`` is fixed and no Gaussian parameter changes (gradients flow only into the poses). The loss is

    L_window = mean_{i in W} L_photo(R(G, P_i), I_i) + lambda_cons * L_cons,
    L_cons   = sum_i c_i (L_R^i + L_t^i) / max(sum_i c_i, eps),
    L_R^i    = mean((R_pred R_hat^T - I)^2),   L_t^i = SmoothL1(t_pred / s_i, t_hat / s_i),   s_i = max(|t_hat|, eps),

where ``(R_pred, t_pred)`` is the relative pose ``P_i P_{i-1}^{-1}`` the window currently implies and
``(R_hat, t_hat)`` the tracked ``Delta_hat_{i-1->i}``. With the ``adam`` solver ``L_photo`` is the paper's
``(1 - l) L1 + l (1 - SSIM)`` and Adam runs ``N_joint`` steps; with ``gn`` it is the tracker's robust colour (+ depth)
cost and Levenberg-Marquardt solves for all free poses jointly: the photometric blocks of the normal equations are
per pose (their Jacobians come from the tracker's :class:`AlignmentLevel`), the consistency loss couples neighbours
and enters through its exact gradient and Hessian (autograd, projected to positive semi-definite). ``lambda_cons``
keeps its meaning, a weight relative to the paper's ``L_photo``: the robust cost is hundreds of times smaller than
``L1 + SSIM`` (+ depth L1), so in ``gn`` the consistency term is weighed by ``lambda_cons`` times the ratio of the
two at the start of each pyramid level.
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from rrto_slam.camera import Intrinsics
from rrto_slam.config import TrackingConfig, WindowConfig
from rrto_slam.devices import HOST
from rrto_slam.geometry import hat, invert, se3_exp
from rrto_slam.losses import depth_l1, photometric_loss
from rrto_slam.render import GaussianCloud, RenderOutput, render
from rrto_slam.stopping import stop_point
from rrto_slam.tracking import (
    AlignmentLevel,
    Linearization,
    fd_steps,
    level_config,
    level_tolerance,
    levenberg_marquardt,
)

Tensor = torch.Tensor


@dataclass
class WindowResult:
    """Refined world-to-camera poses of the window (anchor first, unchanged), iterations run, loss before/after."""

    poses: list[Tensor]
    iters: int
    loss_before: float
    loss_after: float


def consistency_loss(poses: Tensor, measured: Tensor, weights: Tensor, eps: float = 1e-3) -> Tensor:
    """``L_cons`` of the window.

    Args:
        poses: (n + 1, 4, 4) world-to-camera poses, anchor first.
        measured: (n, 4, 4) tracked ``Delta_hat_{i-1->i}`` for i = 1..n.
        weights: (n,) the c_i (ones for the uniform variants).
    """
    rel = poses[1:] @ invert(poses[:-1])
    r_pred, t_pred = rel[:, :3, :3], rel[:, :3, 3]
    r_hat, t_hat = measured[:, :3, :3], measured[:, :3, 3]
    eye = torch.eye(3, dtype=poses.dtype, device=poses.device)
    l_r = ((r_pred @ r_hat.transpose(-1, -2) - eye) ** 2).mean((-1, -2))
    s = torch.linalg.norm(t_hat, dim=-1).clamp_min(eps)[:, None]
    l_t = F.smooth_l1_loss(t_pred / s, t_hat / s, reduction="none").mean(-1)
    return (weights * (l_r + l_t)).sum() / weights.sum().clamp_min(eps)


def refine_window(cloud: GaussianCloud, camera: Intrinsics, images: list[Tensor], depths: list[Tensor | None],
                  poses: list[Tensor], measured: list[Tensor], weights: list[float] | None, cfg: WindowConfig,
                  tracking: TrackingConfig, backend: str = "auto", median_depth: float = 1.0,
                  eps: float = 1e-3, beside: Executor | None = None, compiled: bool = True) -> WindowResult:
    """Refine ``poses[1:]`` of a window against the frozen ``cloud``; ``poses[0]`` is the anchor.

    Args:
        images / depths: frames of the window, in window order (depth ``None`` or 0 where invalid).
        poses: world-to-camera (4, 4) poses, anchor first.
        measured: the tracked ``Delta_hat_{i-1->i}`` for i = 1..n (len(poses) - 1 of them).
        weights: c_i for the consistency loss, or ``None`` for the photometric-only variant (no consistency term).
        beside: a second thread (``gn``): the poses' renders and systems, independent of each other, are shared
            between it and this one (the same results; ``overlap_stages`` in the pipeline).
        compiled: the host's compiled kernels (:func:`~rrto_slam.render.render`'s argument).
    """
    n = len(poses) - 1
    poses = [p.detach().double() for p in poses]
    if n < 1:
        return WindowResult(poses, 0, 0.0, 0.0)
    frozen = cloud.detach()
    meas = torch.stack([m.detach().double() for m in measured])
    lam_cons = cfg.lambda_cons if weights is not None else 0.0
    w = torch.tensor(weights if weights is not None else [1.0] * n, dtype=torch.float64, device=HOST)
    if tracking.solver == "adam":
        return _refine_adam(frozen, camera, images, depths, poses, meas, w, lam_cons, cfg, tracking, backend, eps,
                            compiled)
    if tracking.solver == "gn":
        return _refine_gn(frozen, camera, images, depths, poses, meas, w, lam_cons, cfg, tracking, backend,
                          median_depth, eps, beside, compiled)
    raise ValueError(f"unknown tracking solver {tracking.solver!r} (choose 'gn' or 'adam')")


# -- adam (the paper's protocol) ------------------------------------------------------------------------------------


def _paper_photo(cloud, camera, images, depths, poses: Tensor, tracking: TrackingConfig, backend,
                 compiled: bool = True) -> Tensor:
    """The photometric part of ``L_window`` as the paper writes it (L1 / SSIM, + the depth L1 when enabled), the
    mean over |W| frames; the anchor's term is constant and counted as zero."""
    renders = [render(cloud, camera, poses[i].to(images[i].dtype), backend=backend, compiled=compiled)
               for i in range(1, len(poses))]
    return _paper_photo_of(renders, images, depths, tracking, compiled)


def _paper_photo_of(renders: list[RenderOutput], images, depths, tracking: TrackingConfig,
                    compiled: bool = True) -> Tensor:
    """:func:`_paper_photo` from the renders (rgb, depth, alpha) of the free poses, already made."""
    photo = 0.0
    for out, image, depth in zip(renders, images[1:], depths[1:]):
        term = photometric_loss(out.rgb.to(image.dtype), image, tracking.lambda_ssim, compiled=compiled)
        if tracking.lambda_depth > 0 and depth is not None:
            valid = (depth > 0) & (out.alpha > tracking.min_alpha)
            term = term + tracking.lambda_depth * depth_l1(out.expected_depth().to(depth.dtype), depth, valid)
        photo = photo + term
    return photo / len(images)


def _refine_adam(cloud, camera, images, depths, poses, meas, w, lam_cons, cfg: WindowConfig, tracking, backend, eps,
                 compiled: bool = True):
    n = len(poses) - 1
    base = torch.stack(poses)
    xi = torch.zeros(n, 6, dtype=torch.float64, device=HOST, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=cfg.lr)

    def loss_at(xi_):
        cur = torch.cat([base[:1], se3_exp(xi_) @ base[1:]])
        total = _paper_photo(cloud, camera, images, depths, cur, tracking, backend, compiled)
        if lam_cons > 0:
            total = total + lam_cons * consistency_loss(cur, meas, w, eps)
        return total

    before = None
    for _ in range(cfg.adam_iters):
        stop_point()
        opt.zero_grad(set_to_none=True)
        loss = loss_at(xi)
        before = float(loss.detach()) if before is None else before
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(loss_at(xi))
        refined = [poses[0]] + list(se3_exp(xi.detach()) @ base[1:])
    return WindowResult(refined, cfg.adam_iters, before if before is not None else after, after)


# -- joint Levenberg-Marquardt --------------------------------------------------------------------------------------


class _Consistency:
    """``lambda_cons * L_cons`` as a function of the stacked left updates of the free poses: its value, exact
    gradient and Gauss-Newton Hessian."""

    def __init__(self, meas: Tensor, w: Tensor, lam: float, eps: float):
        self.meas, self.w, self.lam, self.eps = meas, w, lam, eps

    def value(self, poses: list[Tensor]) -> float:
        if self.lam == 0:
            return 0.0
        return self.lam * float(consistency_loss(torch.stack(poses), self.meas, self.w, self.eps))

    def derivatives(self, poses: list[Tensor]) -> tuple[Tensor, Tensor]:
        """Gradient and Gauss-Newton Hessian at the update 0, in closed form.

        Under ``P_i <- exp(xi_i) P_i`` the relative pose ``A_i = P_i P_{i-1}^-1`` moves by ``G(xi_i) A_i - A_i
        G(xi_{i-1})`` (``G`` the se(3) generator; the anchor's xi is 0). ``L_R`` is a mean of squares of
        ``M = R R_hat^T - I`` and ``L_t`` a SmoothL1 (beta 1) of ``d = (t - t_hat) / s``: the gradient is exact, the
        Hessian keeps the first-order terms (``J^T J``, zero where SmoothL1 is linear), positive semi-definite as
        the photometric blocks' are."""
        n = len(poses) - 1
        dim = 6 * n
        if self.lam == 0:
            return (torch.zeros(dim, dtype=torch.float64, device=HOST),
                    torch.zeros(dim, dim, dtype=torch.float64, device=HOST))
        p = torch.stack(poses)
        rel = p[1:] @ invert(p[:-1])
        rot, t = rel[:, :3, :3], rel[:, :3, 3]
        r_hat, t_hat = self.meas[:, :3, :3], self.meas[:, :3, 3]
        eye = torch.eye(3, dtype=torch.float64, device=HOST)
        gen = hat(eye)  # (3, 3, 3): [e_k]x
        # d R and d t per transition (n, 12, ...): the first six columns move pose i, the last six pose i-1
        d_rot = eye.new_zeros(n, 12, 3, 3)
        d_rot[:, :3] = gen[None] @ rot[:, None]
        d_rot[:, 6:9] = -rot[:, None] @ gen[None]
        d_t = eye.new_zeros(n, 12, 3)
        d_t[:, :3] = torch.linalg.cross(eye[None], t[:, None], dim=-1)  # row k: e_k x t
        d_t[:, 3:6] = eye
        d_t[:, 9:] = -rot.transpose(1, 2)  # row j: -R e_j
        m = (rot @ r_hat.transpose(1, 2) - eye).reshape(n, 9)
        j_m = (d_rot @ r_hat.transpose(1, 2)[:, None]).reshape(n, 12, 9)
        s = torch.linalg.norm(t_hat, dim=-1).clamp_min(self.eps)
        d = (t - t_hat) / s[:, None]
        j_d = d_t / s[:, None, None]
        inside = d.abs() < 1.0  # SmoothL1: quadratic inside beta = 1, linear outside
        slope = torch.where(inside, d, d.sign())
        scale = self.lam * self.w / self.w.sum().clamp_min(self.eps)  # (n,)
        g_loc = scale[:, None] * ((2 / 9) * (j_m @ m[..., None])[..., 0] + (1 / 3) * (j_d @ slope[..., None])[..., 0])
        h_loc = scale[:, None, None] * ((2 / 9) * j_m @ j_m.transpose(1, 2)
                                        + (1 / 3) * (j_d * inside[:, None]) @ j_d.transpose(1, 2))
        grad = eye.new_zeros(dim + 6)  # a leading block for the anchor, dropped below
        hess = eye.new_zeros(dim + 6, dim + 6)
        for i in range(n):  # transition i + 1: pose i + 1 is block i + 1, pose i block i (0: the anchor)
            idx = torch.cat([torch.arange(6 * (i + 1), 6 * (i + 2), device=HOST),
                             torch.arange(6 * i, 6 * (i + 1), device=HOST)])
            grad[idx] += g_loc[i]
            hess[idx[:, None], idx[None, :]] += h_loc[i]
        return grad[6:], hess[6:, 6:]


def _refine_gn(cloud, camera, images, depths, poses, meas, w, lam_cons, cfg: WindowConfig, tracking, backend,
               median_depth, eps, beside=None, compiled: bool = True):
    n = len(poses) - 1
    steps = fd_steps(tracking, median_depth)
    paper = None
    iters = 0
    before = None
    total = 0.0
    kept = None  # each free pose's render at the level's final point, handed to the next level
    schedule = list(zip(cfg.pyramid, cfg.gn_iters))
    for li, (factor, cap) in enumerate(schedule):
        level_cfg = level_config(tracking, factor)
        levels = [AlignmentLevel(cloud, camera, images[i], depths[i], factor, level_cfg, backend, compiled=compiled)
                  for i in range(1, n + 1)]
        probes = kept or _shared(AlignmentLevel.probe, [(lvl, poses[i + 1], steps) for i, lvl in enumerate(levels)],
                                 beside)
        if paper is None and lam_cons > 0:  # at the poses the window came with, from the first level's renders
            paper = float(_paper_photo_of([_as_render(p) for p in probes], images, depths, tracking, compiled))
        first = _linearize(levels, poses, steps, n, probes, beside)
        # lambda_cons weighs L_cons against the paper's photometric loss; the robust least-squares cost here is of
        # another magnitude (halved squared residuals, orders of magnitude below L1 + SSIM + depth L1), so the
        # weight follows their ratio at the level's start and the two terms trade off as in the paper's loss
        ratio = first["photo"] / paper if paper else 1.0
        cons = _Consistency(meas, w, lam_cons * ratio, eps)

        # on the stacked step (its largest pose), in pixels of the image: the window is where a finer image pays, so
        # its stop is not counted at ``tracking.tol_px_width`` as the tracker's is
        small = level_tolerance(tracking, camera, factor, median_depth, tol_px=tracking.tol_px)
        # longer steps and held poses where the depth term is on: on colour alone (monocular input) both let the
        # poses slide along its rotation / translation ambiguity
        depth_term = all(lvl.use_depth for lvl in levels)
        solve = _WindowLevel(levels, cons, steps, small, cfg.hold_converged and depth_term, beside)
        start = solve.linearize(poses, None, lin=first)
        before = start.cost if before is None else before
        res = levenberg_marquardt(poses, solve.linearize, solve.evaluate, solve.retract, small, cap,
                                  tracking.lm_lambda, diag_floor=1e-12, first=start, full_last=li < len(schedule) - 1,
                                  stretch=tracking.step_stretch if depth_term else 1.0)
        poses, total, kept = res.x, res.cost, res.kept
        iters += res.iters
    return WindowResult(poses, iters, before if before is not None else total, total)


class _WindowLevel:
    """The joint solve of one window level: :func:`~rrto_slam.optim.lm.levenberg_marquardt`'s model over the free
    poses (``levels``: one :class:`~rrto_slam.tracking.pose.AlignmentLevel` each, in window order) and the
    consistency term ``cons``. With ``hold``, a pose whose accepted step is ``small`` is held where it is for the
    rest of the level: its rows of the system are fixed (:func:`_fix_rows`), its cost stays that of the trial it was
    accepted at, and it is not rendered again while the others converge."""

    def __init__(self, levels: list[AlignmentLevel], cons: _Consistency, steps: Tensor, small, hold: bool,
                 beside: Executor | None):
        self.levels, self.cons, self.steps, self.small = levels, cons, steps, small
        self.hold, self.beside = hold, beside
        self.n = len(levels)
        self.held: dict[int, tuple[float, object]] = {}  # pose -> the cost and render it is held at
        self.step: Tensor | None = None  # the last trial's step (n, 6) ...
        self.costs: list[tuple[float, object]] = []  # ... and its cost and render per pose

    def linearize(self, poses: list[Tensor], kept, lin: dict | None = None) -> Linearization:
        """The system at ``poses`` (``lin``: their :func:`_linearize` where the caller has it). Called after an
        accepted step, it first holds the poses that step moved by less than the stop."""
        n, held = self.n, self.held
        if lin is None:
            if self.hold:
                held.update({i: self.costs[i] for i in range(n) if i not in held and self.small(self.step[i])})
            lin = _linearize(self.levels, poses, self.steps, n, kept, self.beside, held)
        g_c, h_c = self.cons.derivatives(poses)
        grad, hess = torch.cat(lin["grad"]) + g_c, torch.block_diag(*lin["hess"]) + h_c
        return Linearization(lin["photo"] + self.cons.value(poses), *_fix_rows(grad, hess, held), lin["mask"])

    def evaluate(self, cand: list[Tensor], lin: Linearization, full: bool) -> tuple[float, list]:
        n = self.n
        moving = [i for i in range(n) if i not in self.held]
        trials = _shared(AlignmentLevel.trial, [(self.levels[i], cand[i + 1], lin.aux[i], self.steps if full else None)
                                                for i in moving], self.beside)
        at = {**dict(zip(moving, trials)), **self.held}
        self.costs = [at[i] for i in range(n)]
        return sum(c for c, _ in self.costs) / (n + 1) + self.cons.value(cand), [r for _, r in self.costs]

    def retract(self, poses: list[Tensor], step: Tensor) -> list[Tensor]:
        self.step = step = step.reshape(self.n, 6)
        return [poses[0]] + [poses[i] if i - 1 in self.held else se3_exp(step[i - 1]) @ poses[i]
                             for i in range(1, self.n + 1)]


def _as_render(probe) -> RenderOutput:
    return RenderOutput(probe.rgb, probe.rendered_depth, probe.alpha)


def _shared(fn, calls: list[tuple], beside: Executor | None) -> list:
    """``[fn(*args) for args in calls]``, every other call on ``beside`` (a second thread) where given: each
    pose's work reads only its own level and the frozen model, so the results are the same."""
    if beside is None:
        return [fn(*args) for args in calls]
    there = {i: beside.submit(fn, *args) for i, args in enumerate(calls) if i % 2}
    here = {i: fn(*args) for i, args in enumerate(calls) if not i % 2}
    return [here[i] if i in here else there[i].result() for i in range(len(calls))]


def _linearize(levels: list[AlignmentLevel], poses: list[Tensor], steps: Tensor, n: int, kept=None,
               beside: Executor | None = None, held: dict | None = None) -> dict:
    """Per free pose: robust cost, its gradient and Gauss-Newton Hessian (scaled as the mean over |W|), masks;
    ``kept``: each pose's probe from the accepted trial step, where there is one. A ``held`` pose (index -> its
    cost and render) is not linearised: its cost is the one given, its gradient and Hessian zero."""
    held = held or {}
    moving = [i for i in range(n) if i not in held]
    lins = dict(zip(moving, _shared(AlignmentLevel.normal_equations,
                                    [(levels[i], poses[i + 1], steps, kept[i] if kept is not None else None)
                                     for i in moving], beside)))
    out = {"photo": 0.0, "grad": [], "hess": [], "mask": []}
    for i in range(n):
        if i in held:
            out["photo"] += held[i][0] / (n + 1)
            out["grad"].append(torch.zeros(6, dtype=torch.float64, device=HOST))
            out["hess"].append(torch.zeros(6, 6, dtype=torch.float64, device=HOST))
            out["mask"].append(None)
            continue
        lin = lins[i]
        n_col = lin.aux[0].numel() * 3
        out["photo"] += lin.cost / (n + 1)
        out["grad"].append(lin.grad / (n_col * (n + 1)))
        out["hess"].append(lin.hess / (n_col * (n + 1)))
        out["mask"].append(lin.aux)
    return out


def _fix_rows(grad: Tensor, hess: Tensor, held) -> tuple[Tensor, Tensor]:
    """The joint system with the ``held`` poses' rows fixed: their step is exactly zero and the others' is the solve
    with them in place (their consistency terms still count)."""
    for i in held:
        rows = slice(6 * i, 6 * i + 6)
        grad[rows] = 0
        hess[rows, :] = 0
        hess[:, rows] = 0
        hess[rows, rows] = torch.eye(6, dtype=hess.dtype, device=hess.device)
    return grad, hess
