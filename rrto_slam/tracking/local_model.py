"""Local Gaussian model of a reference frame (DESIGN section 1, step 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import LocalModelConfig
from rrto_slam.losses import psnr
from rrto_slam.render import GaussianCloud, render
from rrto_slam.render.gaussians import lift_rgbd

Tensor = torch.Tensor


@dataclass
class LocalModel:
    """Gaussians of one frame, in that frame's camera coordinates (its own pose is the identity)."""

    cloud: GaussianCloud
    iters: int
    psnr: float
    median_depth: float
    measured: Tensor | None = None  # (N,) bool: splats lifted from a measured depth, not a filled hole


def build_local_model(rgb: Tensor, depth: Tensor, camera: Intrinsics, cfg: LocalModelConfig,
                      backend: str = "auto", measured: Tensor | None = None) -> LocalModel:
    """Lift one Gaussian per pixel and fit colours, opacities and scales to the frame, positions frozen.

    Args:
        rgb: (H, W, 3) in [0, 1]; depth: (H, W) z-depth, every pixel > 0 (fill holes first).
        measured: optional (H, W) bool, the pixels whose depth was measured rather than filled; kept per splat
            so tracking can compare geometry on measured splats only.
    Stops when the render reaches ``cfg.psnr_target`` dB or after ``cfg.max_iters`` Adam steps.
    """
    cloud = lift_rgbd(rgb, depth, camera, opacity=cfg.opacity, scale_factor=cfg.scale_factor)
    eye = torch.eye(4, dtype=rgb.dtype, device=rgb.device)
    iters = 0
    with torch.no_grad():
        quality = psnr(render(cloud, camera, eye, backend=backend).rgb, rgb)
    if cfg.max_iters > 0 and quality < cfg.psnr_target:
        cloud.requires_grad_(True, names=("colors", "opacity_logits", "log_scales"))
        opt = torch.optim.Adam([
            {"params": [cloud.colors], "lr": cfg.lr_color},
            {"params": [cloud.opacity_logits], "lr": cfg.lr_opacity},
            {"params": [cloud.log_scales], "lr": cfg.lr_scale},
        ])
        while iters < cfg.max_iters:
            opt.zero_grad(set_to_none=True)
            out = render(cloud, camera, eye, backend=backend)
            loss = (out.rgb - rgb).abs().mean()
            loss.backward()
            opt.step()
            with torch.no_grad():
                cloud.colors.clamp_(0.0, 1.0)  # unclamped, the fit sharpens by overshooting: sparkles at new views
            iters += 1
            quality = psnr(out.rgb.detach(), rgb)  # of the render before this step: one step behind, no extra render
            if quality >= cfg.psnr_target:
                break
        cloud = cloud.detach()
    kept = measured.reshape(-1)[(depth > 0).reshape(-1)] if measured is not None else None
    return LocalModel(cloud, iters, quality, float(depth.median()), kept)
