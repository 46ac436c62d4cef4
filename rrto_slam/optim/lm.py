"""The Levenberg-Marquardt core shared by the tracker (one pose) and the window refinement (several poses).

The caller supplies the model: ``linearize(x, kept)`` returns the cost at ``x``, its gradient and Gauss-Newton
Hessian and whatever the trial evaluations need (masks, compositing order); ``evaluate(x, lin, full)`` the cost of
a trial point under that linearisation's masks, and what it rendered there, which the linearisation at an accepted
point starts from (``kept``); ``retract(x, step)`` the trial point. Each iteration tries up to four dampings
(Marquardt's scaling by the Hessian's diagonal) and keeps the first that lowers the cost. With ``stretch`` above 1
each step is taken longer by what the previous accepted one said of the cost's curvature along it
(:func:`stretch_after`): photometric costs are flatter than their Gauss-Newton model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rrto_slam.stopping import stop_point

Tensor = torch.Tensor


@dataclass
class Linearization:
    """The model at one point: ``cost`` (float), ``grad`` (n,), ``hess`` (n, n), and ``aux`` for trial evaluations."""

    cost: float
    grad: Tensor
    hess: Tensor
    aux: Any = None
    scale: float = 1.0  # cost per unit of ``grad . step`` (a caller whose grad and hess are sums of a mean cost: 1 / n)


@dataclass
class LMResult:
    x: Any
    cost: float
    iters: int
    converged: bool  # stopped on ``small`` or on no further decrease, not on the iteration cap
    kept: Any = None  # the evaluation at ``x`` (see :func:`levenberg_marquardt`)


def levenberg_marquardt(x, linearize: Callable[[Any, Any], Linearization],
                        evaluate: Callable[[Any, Linearization, bool], tuple[float, Any]],
                        retract: Callable[[Any, Tensor], Any], small: Callable[[Tensor], bool], max_iters: int,
                        lam: float, diag_floor: float = 1e-9, attempts: int = 4,
                        first: Linearization | None = None, kept: Any = None, full_last: bool = False,
                        stretch: float = 1.0) -> LMResult:
    """Minimise from ``x`` for at most ``max_iters`` iterations; stop once an accepted step is ``small`` or no
    damping lowers the cost. ``lam``: the initial damping (divided by 3 after a success, times 4 after a failure).

    ``evaluate(x, lin, full)`` returns the trial cost and what it computed on the way (the render at the trial
    point); with ``full`` that includes what ``linearize(x, kept)`` needs, so an accepted step's point is
    linearised from its trial evaluation instead of being rendered again. A trial whose step is ``small`` ends the
    solve when accepted and is evaluated without (``full_last``: with, for a caller that goes on from the final
    point, as the next pyramid level does). ``first``: the linearisation at ``x`` where the caller already has it;
    ``kept``: else what an evaluation at ``x`` returned, for the first linearisation.
    ``LMResult.kept``: the evaluation at the returned point, where there is one. ``stretch``: the most the damped
    step is multiplied by (:func:`stretch_after`; 1: plain Levenberg-Marquardt); ``small`` judges the step before
    it, so the stop is the same."""
    lin = first if first is not None else linearize(x, kept)
    iters = 0
    length = 1.0  # the multiple of the damped step taken
    for _ in range(max_iters):
        stop_point()
        iters += 1
        improved = False
        step = None
        for _attempt in range(attempts):
            a = lin.hess + lam * torch.diag(torch.diag(lin.hess).clamp_min(diag_floor))
            try:
                step = -torch.linalg.solve(a, lin.grad)
            except RuntimeError:
                lam *= 10
                continue
            taken = step * length if length != 1.0 else step
            cand = retract(x, taken)
            cost, at_cand = evaluate(cand, lin, full_last or not small(step))
            if np.isfinite(cost) and cost < lin.cost:
                if stretch > 1.0:
                    length = stretch_after(lin, taken, cost, length, stretch)
                x, kept = cand, at_cand
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            length = 1.0
            lam *= 4
        if not improved:
            return LMResult(x, lin.cost, iters, True, None)
        if small(step):
            return LMResult(x, cost, iters, True, kept)
        lin = linearize(x, kept)  # masks follow the accepted point
    return LMResult(x, lin.cost, iters, False, kept)


def stretch_after(lin: Linearization, taken: Tensor, cost: float, length: float, stretch: float) -> float:
    """The multiple of the damped step for the next iteration, after ``taken`` (``length`` times the damped step)
    lowered the cost from ``lin.cost`` to ``cost``: the parabola through the cost at 0 and at the step, with the
    slope ``grad . taken`` at 0, is lowest at ``-slope / (2 (cost - lin.cost - slope))`` steps; the next step is
    taken that much longer than this one was, within [1, ``stretch``] (a cost that fell by more than its slope
    says, no parabola: the longest)."""
    slope = float(lin.grad @ taken) * lin.scale
    curvature = cost - lin.cost - slope
    best = -slope / (2 * curvature) if curvature > 0 else stretch
    return min(max(length * best, 1.0), stretch)


def step_pixels(step: Tensor, focal: float, median_depth: float) -> float:
    """Largest image motion (pixels) of a pose step [omega, v] (or a (n, 6) stack): focal x (|omega| + |v| / depth)."""
    s = step.reshape(-1, 6)
    return float((focal * (s[:, :3].norm(dim=1) + s[:, 3:].norm(dim=1) / max(median_depth, 1e-6))).max())
