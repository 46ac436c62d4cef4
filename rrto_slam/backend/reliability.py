"""Cycle-consistency confidence and the gated kinematic warm start (docs/design.md section 1, steps 3 and 4).

Poses here are world-to-camera relative transforms: ``Delta_{a->b} = P_b P_a^{-1}`` (4x4, float64).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rrto_slam.config import ReliabilityConfig
from rrto_slam.geometry import rotation_angle

# the defaults are the configuration's (stated once, in ReliabilityConfig)
THETA0_DEG = ReliabilityConfig.theta0_deg
EPS = ReliabilityConfig.eps
TAU_C = ReliabilityConfig.tau_c


@dataclass(frozen=True)
class CycleConfidence:
    """``c`` in (0, 1] and the residuals it is made of: ``e_t`` (scene units), ``e_t_norm``, ``e_r`` (radians)."""

    c: float
    e_t: float
    e_t_norm: float
    e_r: float


def cycle_confidence(delta_fwd: np.ndarray, delta_bwd: np.ndarray, theta0_deg: float = THETA0_DEG,
                     eps: float = EPS) -> CycleConfidence:
    """Reliability of a forward / backward tracked pair (RRTO's cycle check).

    Args:
        delta_fwd: (4, 4) ``Delta_{k-1->k}``, tracked against frame k-1's local model.
        delta_bwd: (4, 4) ``Delta_{k->k-1}``, tracked independently against frame k's local model.
    ``C = Delta_bwd Delta_fwd``; ``e_t = |t(C)|``; ``e_t_norm = e_t / max(|t(Delta_fwd)|, eps)``;
    ``e_r = arccos(clip((tr R(C) - 1) / 2, -1, 1))``; ``c = exp(-(e_t_norm + e_r / theta0) / 2)``.
    """
    cyc = np.asarray(delta_bwd, np.float64) @ np.asarray(delta_fwd, np.float64)
    e_t = float(np.linalg.norm(cyc[:3, 3]))
    e_t_norm = e_t / max(float(np.linalg.norm(np.asarray(delta_fwd)[:3, 3])), eps)
    # arccos(clip((tr R - 1) / 2)) as the paper writes it, evaluated as atan2(|sin|, cos): the same angle on
    # [0, pi], without arccos's loss of precision next to 0 (exact inverses give exactly c = 1)
    e_r = float(rotation_angle(cyc[:3, :3]))
    c = math.exp(-0.5 * (e_t_norm + e_r / math.radians(theta0_deg)))
    return CycleConfidence(c, e_t, e_t_norm, e_r)


def normaliser_floor(eps: float, eps_px: float, median_depth: float, focal: float) -> float:
    """The floor of ``e_t``'s normaliser ``max(|t(Delta_fwd)|, floor)``: the paper's ``eps`` (scene units), or the
    translation that moves the image by ``eps_px`` pixels at ``median_depth`` (``focal`` in pixels), the larger.

    A step the image does not resolve is mostly the tracker's own error: on a turn in place, dividing the cycle's
    translation by it gives the transitions whose spurious translation is largest the highest confidence. In pixels
    it is also the same floor at every scene scale (a monocular run's units are arbitrary; 1e-3 is not).
    """
    return max(eps, eps_px * median_depth / focal)


def motion_prior(prev_delta: np.ndarray | None, prev_confidence: float | None, tau_c: float = TAU_C,
                 gated: bool = True) -> tuple[np.ndarray, bool]:
    """Warm start for the next transition: the previous one when it was reliable, else identity.

    Returns ``(init (4, 4), used_prior)``. ``gated=False`` (the mp-ungated variant) always reuses it.
    """
    if prev_delta is None:
        return np.eye(4), False
    if gated and (prev_confidence is None or prev_confidence < tau_c):
        return np.eye(4), False
    return np.array(prev_delta, dtype=np.float64), True
