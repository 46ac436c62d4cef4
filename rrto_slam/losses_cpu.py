"""Compiled SSIM (Numba) with a hand-written backward: what :func:`rrto_slam.losses.ssim_map` runs on the CPU.

The same map as the PyTorch reference (``losses.ssim_map_torch``, the test oracle): an 11-tap Gaussian window of
sigma 1.5 applied separably with zero padding, the five local moments, Wang et al.'s formula per channel, the mean
over channels. PyTorch's grouped convolutions on images this small spend most of their time outside the
arithmetic (``tools/bench_stages.py``, part "L1 + SSIM loss"); here the passes are plain loops over rows, in
float64, run in parallel, and the backward pass is the closed form: the window is symmetric, so blurring with
zero padding is its own adjoint. The gradient reaches the first image only (the second is the target).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from rrto_slam import restore_torch_threads

Tensor = torch.Tensor

C1, C2 = 0.01**2, 0.03**2
TAPS = 11  # the window the kernels are compiled for; another size takes the PyTorch path


@numba.njit(parallel=True, cache=True, nogil=True, fastmath=True)
def _blur(src, g, out):
    """Separable zero-padded blur of the planes ``src`` (P, H, W) by the ``TAPS`` symmetric taps ``g`` into
    ``out``. Rows are copied into a zero-padded buffer first and the tap count is a compile-time constant, so the
    horizontal sums unroll and vectorise over the row; the vertical pass adds whole rows."""
    n_planes, h, w = src.shape
    pad = TAPS // 2
    tmp = np.empty_like(src)
    for r in numba.prange(n_planes * h):
        p, y = r // h, r % h
        padded = np.zeros(w + 2 * pad)
        for x in range(w):
            padded[x + pad] = src[p, y, x]
        for x in range(w):
            acc = 0.0
            for t in range(TAPS):
                acc += g[t] * padded[x + t]
            tmp[p, y, x] = acc
    for r in numba.prange(n_planes * h):
        p, y = r // h, r % h
        acc = np.zeros(w)
        for t in range(max(0, pad - y), min(TAPS, h + pad - y)):
            gt = g[t]
            yy = y + t - pad
            for x in range(w):
                acc[x] += gt * tmp[p, yy, x]
        for x in range(w):
            out[p, y, x] = acc[x]


@numba.njit(parallel=True, cache=True, nogil=True)
def _moments(x, y):
    """The five planes blurred for SSIM, per channel: x, y, x^2, y^2, x y; (5, C, H, W) from (C, H, W)."""
    c, h, w = x.shape
    out = np.empty((5, c, h, w))
    for r in numba.prange(c * h):
        ch, i = r // h, r % h
        for j in range(w):
            a, b = x[ch, i, j], y[ch, i, j]
            out[0, ch, i, j] = a
            out[1, ch, i, j] = b
            out[2, ch, i, j] = a * a
            out[3, ch, i, j] = b * b
            out[4, ch, i, j] = a * b
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _ssim_terms(m):
    """Per channel and pixel from the blurred moments ``m`` (5, C, H, W): s, A1, A2, B1, B2 (5, C, H, W) and the
    channel mean of s (H, W)."""
    _, c, h, w = m.shape
    out = np.empty((5, c, h, w))
    mean = np.zeros((h, w))
    for i in numba.prange(h):
        for j in range(w):
            for ch in range(c):
                mx, my = m[0, ch, i, j], m[1, ch, i, j]
                a1 = 2.0 * mx * my + C1
                a2 = 2.0 * (m[4, ch, i, j] - mx * my) + C2
                b1 = mx * mx + my * my + C1
                b2 = (m[2, ch, i, j] - mx * mx) + (m[3, ch, i, j] - my * my) + C2
                s = (a1 * a2) / (b1 * b2)
                out[0, ch, i, j] = s
                out[1, ch, i, j] = a1
                out[2, ch, i, j] = a2
                out[3, ch, i, j] = b1
                out[4, ch, i, j] = b2
                mean[i, j] += s / c
    return out, mean


@numba.njit(parallel=True, cache=True, nogil=True)
def _moment_grads(g, m, terms):
    """dL / d(blurred x, x^2, x y) per channel (3, C, H, W) from dL / d(mean SSIM map) ``g`` (H, W)."""
    _, c, h, w = m.shape
    out = np.empty((3, c, h, w))
    for r in numba.prange(c * h):
        ch, i = r // h, r % h
        for j in range(w):
            gs = g[i, j] / c
            s, a1, a2, b1, b2 = (terms[0, ch, i, j], terms[1, ch, i, j], terms[2, ch, i, j], terms[3, ch, i, j],
                                 terms[4, ch, i, j])
            mx, my = m[0, ch, i, j], m[1, ch, i, j]
            d_a1 = gs * a2 / (b1 * b2)
            d_a2 = gs * a1 / (b1 * b2)
            d_b1 = -gs * s / b1
            d_b2 = -gs * s / b2
            out[0, ch, i, j] = 2.0 * my * (d_a1 - d_a2) + 2.0 * mx * (d_b1 - d_b2)  # d mu_x
            out[1, ch, i, j] = d_b2  # d E[x^2]
            out[2, ch, i, j] = 2.0 * d_a2  # d E[x y]
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _input_grad(bg, x, y):
    """dL / dx (C, H, W) from the blurred moment gradients ``bg`` (3, C, H, W): the blur is its own adjoint."""
    c, h, w = x.shape
    out = np.empty((c, h, w))
    for r in numba.prange(c * h):
        ch, i = r // h, r % h
        for j in range(w):
            out[ch, i, j] = bg[0, ch, i, j] + 2.0 * x[ch, i, j] * bg[1, ch, i, j] + y[ch, i, j] * bg[2, ch, i, j]
    return out


def gaussian_window(size: int, sigma: float, dtype, device) -> Tensor:
    """The normalised 1D Gaussian taps of SSIM's window (the reference's, :func:`rrto_slam.losses.ssim_map`)."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return g


def _planes(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float64).permute(2, 0, 1).numpy())


class _SSIMMap(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, window: int, sigma: float):
        g = gaussian_window(window, sigma, torch.float64, "cpu").numpy()
        x, y = _planes(a), _planes(b)
        moments = _moments(x, y)
        blurred = np.empty_like(moments)
        _blur(moments.reshape(-1, *x.shape[1:]), g, blurred.reshape(-1, *x.shape[1:]))
        terms, mean = _ssim_terms(blurred)
        restore_torch_threads()
        ctx.save = (g, x, y, blurred, terms)
        return torch.from_numpy(mean).to(a.dtype)

    @staticmethod
    def backward(ctx, grad):
        g, x, y, blurred, terms = ctx.save
        bg = _moment_grads(np.ascontiguousarray(grad.detach().to(torch.float64).numpy()), blurred, terms)
        back = np.empty_like(bg)
        _blur(bg.reshape(-1, *x.shape[1:]), g, back.reshape(-1, *x.shape[1:]))
        dx = _input_grad(back, x, y)
        restore_torch_threads()
        return torch.from_numpy(dx).permute(1, 2, 0).to(grad.dtype), None, None, None


def ssim_map_cpu(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-pixel SSIM (H, W) of two (H, W, C) CPU images, differentiable w.r.t. ``a``."""
    return _SSIMMap.apply(a, b, window, sigma)
