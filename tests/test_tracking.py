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
