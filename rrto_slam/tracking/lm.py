"""The Levenberg-Marquardt core shared by the tracker (one pose) and the window refinement (several poses).

The caller supplies the model: ``linearize(x)`` returns the cost at ``x``, its gradient and Gauss-Newton Hessian
and whatever the trial evaluations need (masks, compositing order); ``evaluate(x, lin)`` the cost of a trial
point under that linearisation's masks; ``retract(x, step)`` the trial point. Each iteration tries up to four
dampings (Marquardt's scaling by the Hessian's diagonal) and keeps the first that lowers the cost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

Tensor = torch.Tensor


@dataclass
class Linearization:
    """The model at one point: ``cost`` (float), ``grad`` (n,), ``hess`` (n, n), and ``aux`` for trial evaluations."""

    cost: float
    grad: Tensor
    hess: Tensor
    aux: Any = None


@dataclass
class LMResult:
    x: Any
    cost: float
    iters: int
    converged: bool  # stopped on ``small`` or on no further decrease, not on the iteration cap


def levenberg_marquardt(x, linearize: Callable[[Any], Linearization], evaluate: Callable[[Any, Linearization], float],
                        retract: Callable[[Any, Tensor], Any], small: Callable[[Tensor], bool], max_iters: int,
                        lam: float, diag_floor: float = 1e-9, attempts: int = 4,
                        first: Linearization | None = None) -> LMResult:
    """Minimise from ``x`` for at most ``max_iters`` iterations; stop once an accepted step is ``small`` or no
    damping lowers the cost. ``lam``: the initial damping (divided by 3 after a success, times 4 after a failure).
    ``first``: the linearisation at ``x`` where the caller already has it."""
    lin = first if first is not None else linearize(x)
    iters = 0
    for _ in range(max_iters):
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
            cand = retract(x, step)
            cost = evaluate(cand, lin)
            if np.isfinite(cost) and cost < lin.cost:
                x = cand
                lam = max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 4
        if not improved or small(step):
            return LMResult(x, lin.cost if not improved else cost, iters, True)
        lin = linearize(x)  # masks and order follow the accepted point
    return LMResult(x, lin.cost, iters, False)


def step_pixels(step: Tensor, focal: float, median_depth: float) -> float:
    """Largest image motion (pixels) of a pose step [omega, v] (or a (n, 6) stack): focal x (|omega| + |v| / depth)."""
    s = step.reshape(-1, 6)
    return float((focal * (s[:, :3].norm(dim=1) + s[:, 3:].norm(dim=1) / max(median_depth, 1e-6))).max())
