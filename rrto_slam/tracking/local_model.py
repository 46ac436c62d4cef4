"""Local Gaussian model of a reference frame (docs/design.md section 1, step 1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import LocalModelConfig
from rrto_slam.losses import psnr
from rrto_slam.optim.adam import adam_step
from rrto_slam.render import DEFAULT_TILE_SIZE, GaussianCloud, bin_splats, render, resolve_backend
from rrto_slam.render.composite_cpu import composite_arrays, composite_backward_arrays, pack_records
from rrto_slam.render.gaussians import lift_rgbd
from rrto_slam.render.projection_cpu import frozen_geometry, project_frozen, project_frozen_backward
from rrto_slam.stopping import stop_point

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
                      backend: str = "auto", measured: Tensor | None = None, compiled: bool = True) -> LocalModel:
    """Lift one Gaussian per pixel and fit colours, opacities and scales to the frame, positions frozen.

    Args:
        rgb: (H, W, 3) in [0, 1]; depth: (H, W) z-depth, every pixel > 0 (fill holes first).
        measured: optional (H, W) bool, the pixels whose depth was measured rather than filled; kept per splat
            so tracking can compare geometry on measured splats only.
    Stops when the render reaches ``cfg.psnr_target`` dB or after ``cfg.max_iters`` Adam steps (on the L1 colour
    loss; colours clamped to [0, 1] after each step). On the ``cpu`` backend with the compiled kernels the loop runs
    on them directly (:func:`_fit_compiled`; ``compiled`` off: through autograd on any backend), else through
    autograd.
    """
    cloud = lift_rgbd(rgb, depth, camera, opacity=cfg.opacity, scale_factor=cfg.scale_factor)
    if resolve_backend(backend, cloud.means.device) == "cpu" and compiled and cloud.sh_rest is None:
        cloud, iters, quality = _fit_compiled(cloud, rgb, camera, cfg)
    else:
        cloud, iters, quality = _fit_autograd(cloud, rgb, camera, cfg, backend, compiled)
    kept = measured.reshape(-1)[(depth > 0).reshape(-1)] if measured is not None else None
    return LocalModel(cloud, iters, quality, float(depth.median()), kept)


def _fit_autograd(cloud: GaussianCloud, rgb: Tensor, camera: Intrinsics, cfg: LocalModelConfig, backend: str,
                  compiled: bool = True):
    eye = torch.eye(4, dtype=rgb.dtype, device=rgb.device)
    iters = 0
    with torch.no_grad():
        quality = psnr(render(cloud, camera, eye, backend=backend, compiled=compiled).rgb, rgb)
    if cfg.max_iters > 0 and quality < cfg.psnr_target:
        cloud.requires_grad_(True, names=FITTED)
        opt = torch.optim.Adam([{"params": [getattr(cloud, name)], "lr": lr} for name, lr in _rates(cfg)])
        while iters < cfg.max_iters:
            stop_point()
            opt.zero_grad(set_to_none=True)
            out = render(cloud, camera, eye, backend=backend, compiled=compiled)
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
    return cloud, iters, quality


FITTED = ("colors", "opacity_logits", "log_scales")
# the compositor's gradient columns the frozen projection's chain rule reads: mean2d, conic, depth, opacity
_PROJECTED = np.array([0, 1, 2, 3, 4, 9, 5])


def _rates(cfg: LocalModelConfig) -> list[tuple[str, float]]:
    return list(zip(FITTED, (cfg.lr_color, cfg.lr_opacity, cfg.lr_scale)))


def _fit_compiled(cloud: GaussianCloud, rgb: Tensor, camera: Intrinsics, cfg: LocalModelConfig):
    """:func:`_fit_autograd` on the ``cpu`` backend's kernels without autograd: per step the projection at the
    identity, the compositor forward and backward of the L1 loss, the projection's chain rule to the fitted
    parameters, and Adam's update as PyTorch writes it (in float64). The same steps and stop (the step after the
    render that reaches the target is taken, as there), without autograd's per-operation overhead; the render
    before the first step is the one that measures the start.

    Centres and rotations stay put, so what the projection computes from them is computed once
    (:func:`~rrto_slam.render.projection_cpu.frozen_geometry`), and so is the depth order: the tiles are binned
    once and binned again only when a splat's footprint outgrows the radius it was binned with. A tile's entries
    whose splat has shrunk away from it draw nothing, so images and gradients are those of binning every step, to
    the bit."""
    f64 = lambda t: np.ascontiguousarray(t.detach().to(torch.float64).numpy())  # noqa: E731
    params = {name: f64(getattr(cloud, name)) for name in FITTED}
    moments = {name: (np.zeros_like(p), np.zeros_like(p)) for name, p in params.items()}
    target = f64(rgb)
    geo = frozen_geometry(f64(cloud.means), f64(cloud.quats), np.eye(4), camera)
    h, w = camera.height, camera.width
    no_grad = np.zeros((h, w))
    iters, quality = 0, float("nan")
    bins, binned_index, binned_radii = None, None, None
    while True:
        stop_point()
        out = project_frozen(geo, params["log_scales"], params["opacity_logits"], camera)
        index = np.flatnonzero(out[:, 8] > 0.5)
        every = len(index) == len(out)  # as a local model's Gaussians always are: no copies then
        sel = out if every else out[index]
        means2d, depths, radii = sel[:, 0:2], sel[:, 5], sel[:, 6]
        if _stale_bins(bins, index, radii, binned_index, binned_radii):
            binned_index, binned_radii = index, radii
            bins = bin_splats(means2d, binned_radii, depths, w, h, DEFAULT_TILE_SIZE["cpu"])
        rec = pack_records(means2d, sel[:, 2:5], sel[:, 7], params["colors"] if every else params["colors"][index],
                           depths)
        image, _, trans, last = composite_arrays(rec, bins, w, h)
        quality = _psnr(image, target)  # of the render before this step, as in the autograd loop
        if iters == 0 and (cfg.max_iters <= 0 or quality >= cfg.psnr_target):
            break  # the lifted model is good enough as it is
        g_image = np.sign(image - target) / image.size  # d mean|image - target| / d image
        g = composite_backward_arrays(rec, bins, w, h, trans, last, g_image, no_grad, no_grad, len(index))
        g_proj = np.take(g, _PROJECTED, axis=1)  # take: faster than fancy indexing over columns
        g_scales, g_logits = project_frozen_backward(geo, params["log_scales"], params["opacity_logits"], index,
                                                     g_proj)
        if every:
            g_colors = np.ascontiguousarray(g[:, 6:9])
        else:
            g_colors = np.zeros_like(params["colors"])
            g_colors[index] = g[:, 6:9]
        iters += 1
        for (name, lr), grad in zip(_rates(cfg), (g_colors, g_logits, g_scales)):
            adam_step(params[name], grad, *moments[name], lr, iters)
        np.clip(params["colors"], 0.0, 1.0, out=params["colors"])
        if quality >= cfg.psnr_target or iters >= cfg.max_iters:
            break
    fitted = {name: torch.from_numpy(params[name]).to(getattr(cloud, name).dtype) for name in FITTED}
    return GaussianCloud(cloud.means, cloud.quats, fitted["log_scales"], fitted["opacity_logits"],
                         fitted["colors"]), iters, quality


def _stale_bins(bins, index: np.ndarray, radii: np.ndarray, binned_index, binned_radii) -> bool:
    """Whether the local fit must bin again: no bins yet, another set of splats kept, or a splat whose footprint
    has outgrown the radius it was binned with."""
    return bins is None or not np.array_equal(index, binned_index) or bool(np.any(radii > binned_radii))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else -10 * math.log10(mse)
