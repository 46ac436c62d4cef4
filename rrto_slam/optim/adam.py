"""Adam, as ``torch.optim.Adam`` computes it (default betas and eps, no weight decay), without ``torch.optim``: a
compiled pass over flat host arrays (the local model's fit, the map's tensors) and :class:`MapAdam`, the map's
per-tensor optimiser with PyTorch's ``param_groups`` and ``state``."""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rrto_slam import restore_torch_threads
from rrto_slam.devices import HOST, is_host

Tensor = torch.Tensor
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults, which the autograd loop uses


def adam_step(param: np.ndarray, grad: np.ndarray, m: np.ndarray, v: np.ndarray, lr: float, step: int) -> None:
    """``torch.optim.Adam``'s update (default betas and eps, no weight decay), in place."""
    b1, b2 = ADAM_BETAS
    adam_update(param.reshape(-1), grad.reshape(-1), m.reshape(-1), v.reshape(-1), lr / (1 - b1**step),
                 math.sqrt(1 - b2**step), b1, b2, ADAM_EPS)
    restore_torch_threads()


@numba.njit(parallel=True, cache=True, nogil=True)
def adam_update(param, grad, m, v, step_size, bias2_sqrt, b1, b2, eps):
    """One pass of Adam over flat arrays, each element's operations in the order PyTorch's (and numpy's) code
    applies them, so the result is theirs to the bit."""
    for i in numba.prange(param.shape[0]):
        g = grad[i]
        m[i] += (1 - b1) * (g - m[i])
        v[i] = v[i] * b2 + (1 - b2) * g * g
        param[i] -= step_size * m[i] / (math.sqrt(v[i]) / bias2_sqrt + eps)


class MapAdam:
    """Adam over the map's tensors, one parameter group per tensor (``params``, ``lr``, ``name``), no weight decay:
    ``torch.optim.Adam``'s update, its ``param_groups`` and its per-tensor ``state`` (``step``, ``exp_avg``,
    ``exp_avg_sq``), without ``torch.optim``, whose first optimiser imports ``torch._dynamo``: 1.8 s on the first
    frame of every run here. On the host with the compiled kernels the update is one compiled pass over each tensor
    (the local fit's, in PyTorch's order of operations), elsewhere PyTorch's in-place operations."""

    def __init__(self, groups: list[dict], eps: float, betas: tuple[float, float] = (0.9, 0.999),
                 compiled: bool = True):
        self.param_groups = groups
        self.state: dict[Tensor, dict] = {}
        self.eps, self.betas, self.compiled = eps, betas, compiled

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.betas
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state.get(p)
                if not st:
                    st = self.state[p] = {"step": torch.tensor(0.0, device=HOST), "exp_avg": torch.zeros_like(p),
                                          "exp_avg_sq": torch.zeros_like(p)}
                st["step"] += 1
                n = float(st["step"])
                step_size, bias2_sqrt = group["lr"] / (1 - b1**n), math.sqrt(1 - b2**n)
                m, v, g = st["exp_avg"], st["exp_avg_sq"], p.grad
                if self.compiled and is_host(p) and all(t.is_contiguous() for t in (p, g, m, v)):
                    adam_update(p.numpy().reshape(-1), g.numpy().reshape(-1), m.numpy().reshape(-1),
                                v.numpy().reshape(-1), step_size, bias2_sqrt, b1, b2, self.eps)
                else:
                    m.lerp_(g, 1 - b1)
                    v.mul_(b2).addcmul_(g, g, value=1 - b2)
                    p.addcdiv_(m, (v.sqrt() / bias2_sqrt).add_(self.eps), value=-step_size)
        restore_torch_threads()
