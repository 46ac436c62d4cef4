"""Step 2 with its failure handling: the forward solve of frame k against the latest local model, checked, and
retried once where it broke down (docs/design.md section 1, step 2)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import TrackingConfig
from rrto_slam.devices import identity_pose
from rrto_slam.geometry import invert, rotation_angle
from rrto_slam.tracking.local_model import LocalModel
from rrto_slam.tracking.pose import TrackResult, photometric_fit

Tensor = torch.Tensor


def track_checked(solver, local: LocalModel, cam: Intrinsics, rgb: Tensor, depth: Tensor | None, init: Tensor,
                  tc: TrackingConfig, backend: str, candidates=(), compiled: bool = True
                  ) -> tuple[TrackResult, bool, bool]:
    """``solver`` (:func:`~rrto_slam.tracking.track_pose`'s signature) from ``init`` (world-to-camera
    ``Delta_{k-1->k}``, (4, 4) float64), with failure handling: NaN / Inf, a rising loss, an implausible jump.

    A failed solve is retried once from identity with a smaller step (100x the Levenberg-Marquardt damping, a tenth
    of Adam's learning rate). If that fails too, the transition is kept as identity and marked failed; the caller
    gives it c = 0. Returns ``(result, retried, failed)``.
    """
    model, median_depth, splats = local.cloud, local.median_depth, local.measured
    res = solver(model, cam, rgb, depth, init, tc, backend, median_depth, splats, candidates=candidates,
                 compiled=compiled)
    if plausible(res, model, cam, rgb, init, median_depth, tc, backend, compiled):
        return res, False, False
    careful = dataclasses.replace(tc, lm_lambda=tc.lm_lambda * 100, lr=tc.lr / 10)
    eye = identity_pose()
    res = solver(model, cam, rgb, depth, eye, careful, backend, median_depth, splats, candidates=candidates,
                 compiled=compiled)
    if plausible(res, model, cam, rgb, eye, median_depth, tc, backend, compiled):
        return res, True, False
    return TrackResult(eye, float("nan"), res.iters, False), True, True


def plausible(res: TrackResult, model, cam: Intrinsics, rgb: Tensor, init: Tensor, median_depth: float,
              tc: TrackingConfig, backend: str, compiled: bool = True) -> bool:
    """Finite, no larger a step than ``tracking.max_jump_*``, and no worse a fit than the starting pose."""
    if not (np.isfinite(res.loss) and bool(torch.isfinite(res.delta).all())):
        return False
    step = res.delta @ invert(init)
    angle = float(np.degrees(rotation_angle(step[:3, :3].numpy())))
    if float(step[:3, 3].norm()) > tc.max_jump_trans * median_depth or angle > tc.max_jump_rot_deg:
        return False
    start = res.init_loss
    if start is None:
        start = photometric_fit(model, cam, rgb, init, backend, tc.min_alpha, compiled)
    return not (np.isfinite(start) and res.loss > tc.max_loss_rise * start + 1e-6)
