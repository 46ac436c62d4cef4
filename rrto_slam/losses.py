"""Image losses and metrics shared by tracking, mapping and evaluation. Images are (H, W, 3) in [0, 1]."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from rrto_slam.losses_cpu import TAPS, gaussian_window, ssim_map_cpu

Tensor = torch.Tensor


def ssim_map(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5, compiled: bool = True) -> Tensor:
    """Per-pixel SSIM (H, W) of two (H, W, C) images: Gaussian window 11x11, sigma 1.5 (Wang et al. 2004).

    Borders use zero padding, as the 3DGS training loss does. On the CPU with the compiled kernels on (and no
    gradient wanted for ``b``) the compiled map of :mod:`rrto_slam.losses_cpu`, else :func:`ssim_map_torch`.
    """
    if (a.device.type == "cpu" and compiled and window == TAPS
            and not (torch.is_grad_enabled() and b.requires_grad)):
        return ssim_map_cpu(a, b, window, sigma)
    return ssim_map_torch(a, b, window, sigma)


def ssim_map_torch(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """:func:`ssim_map` in PyTorch's convolutions (any device, autograd to both images): the reference."""
    c = a.shape[-1]
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    g = gaussian_window(window, sigma, a.dtype, a.device)
    kx = g.view(1, 1, 1, -1).expand(c, 1, 1, window)
    ky = g.view(1, 1, -1, 1).expand(c, 1, window, 1)
    pad = window // 2

    def blur(t):
        return F.conv2d(F.conv2d(t, kx, padding=(0, pad), groups=c), ky, padding=(pad, 0), groups=c)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x**2
    syy = blur(y * y) - mu_y**2
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s[0].mean(0)


def ssim(a: Tensor, b: Tensor, compiled: bool = True) -> Tensor:
    return ssim_map(a, b, compiled=compiled).mean()


def photometric_loss(render: Tensor, target: Tensor, lambda_ssim: float = 0.2, mask: Tensor | None = None,
                     compiled: bool = True) -> Tensor:
    """``L_photo = (1 - lambda) L1 + lambda (1 - SSIM)`` (docs/design.md section 1, step 2), optionally over a mask
    (``compiled``: :func:`ssim_map`'s)."""
    d = (render - target).abs().mean(-1)
    if lambda_ssim:
        d = (1 - lambda_ssim) * d + lambda_ssim * (1 - ssim_map(render, target, compiled=compiled))
    if mask is None:
        return d.mean()
    m = mask.to(d.dtype)
    return (d * m).sum() / m.sum().clamp_min(1.0)


def depth_l1(rendered: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean |rendered - target| over ``valid`` pixels (metres)."""
    v = valid.to(rendered.dtype)
    return ((rendered - target).abs() * v).sum() / v.sum().clamp_min(1.0)


def psnr(a: Tensor, b: Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return float("inf") if mse == 0 else -10 * math.log10(mse)
