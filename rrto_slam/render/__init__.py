"""Differentiable Gaussian rasterisation: one entry point, :func:`render`, over interchangeable backends.

Backends:
- ``torch``: pure-PyTorch tiled reference (any device); the oracle the others are tested against.
- ``cpu``: Numba-compiled multi-threaded compositor with a hand-written backward (default on CPU).
- ``gsplat``: gsplat's CUDA rasteriser, when gsplat is installed and the tensors live on a CUDA device.
- ``auto``: ``gsplat`` on CUDA when available, else ``cpu``.

Projection (world -> camera -> EWA 2D conics) is PyTorch for ``torch`` and ``cpu``, so gradients w.r.t. the
camera pose come from autograd; gsplat computes pose gradients itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import RENDER_BACKENDS
from rrto_slam.render.composite import TileBins, bin_splats, composite_torch
from rrto_slam.render.gaussians import SH_C0, GaussianCloud
from rrto_slam.render.projection import EPS_2D, Splats, project
from rrto_slam.render.projection_cpu import pose_tangents, project_cpu

Tensor = torch.Tensor

BACKENDS = RENDER_BACKENDS
DEFAULT_TILE_SIZE = {"torch": 16, "cpu": 32}  # cpu: tools/bench_tiles.py

@dataclass
class RenderOutput:
    """What :func:`render` returns.

    Attributes:
        rgb: (H, W, 3) composited colour (plus ``(1 - alpha) * background`` when a background is given).
        depth: (H, W) accumulated depth ``sum_i w_i z_i`` (camera z, NOT divided by alpha): it fades to 0 where
            the image is empty. :meth:`expected_depth` gives the alpha-normalised depth.
        alpha: (H, W) accumulated opacity in [0, 1).
        splats: the projected Gaussians (``None`` for gsplat), e.g. for densification statistics on ``means2d``.
    """

    rgb: Tensor
    depth: Tensor
    alpha: Tensor
    splats: Splats | None = None

    def expected_depth(self, min_alpha: float = 1e-3) -> Tensor:
        """Depth divided by alpha, 0 where alpha < ``min_alpha``."""
        return torch.where(self.alpha >= min_alpha, self.depth / self.alpha.clamp_min(min_alpha),
                           torch.zeros_like(self.depth))


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":  # on a device without gsplat: the PyTorch reference, which runs anywhere
        if device.type == "cpu":
            return "cpu"
        return "gsplat" if device.type == "cuda" and gsplat_available() else "torch"
    if backend == "cpu" and device.type != "cpu":
        raise ValueError("the 'cpu' render backend needs CPU tensors; use 'gsplat' or 'torch' on CUDA")
    if backend == "gsplat" and not gsplat_available():
        raise ValueError("the 'gsplat' render backend needs the gsplat package and a CUDA device")
    return backend


def render(
    cloud: GaussianCloud,
    camera: Intrinsics,
    world_to_camera: Tensor,
    *,
    backend: str = "auto",
    background: Tensor | None = None,
    near: float = 0.01,
    tile_size: int | None = None,
    sort_depths: Tensor | None = None,
    compiled: bool = True,
) -> RenderOutput:
    """Render ``cloud`` seen by ``camera`` at ``world_to_camera`` (4, 4), differentiably.

    Gradients flow to every tensor of the cloud and to ``world_to_camera`` (give it ``requires_grad`` or build
    it from a tangent-space update, e.g. ``se3_exp(xi) @ pose``). ``background`` is an optional (3,) colour
    blended behind the splats.

    ``sort_depths`` (N,) replaces the camera depths as the compositing order (``torch`` and ``cpu`` backends).
    Finite differences need it: near-equal depths (a fronto-parallel wall) swap order under any tiny rotation,
    which makes the image jump where the autograd derivative, taken at a fixed order, sees nothing.

    ``compiled``: ``cpu`` renders project with the compiled kernels (:mod:`rrto_slam.render.projection_cpu`;
    every render but those that need pose gradients). Off, they project with the PyTorch reference: the same
    results to float rounding, slower (``compiled_kernels: false`` in a config; ``configs/default-v1.yaml``
    measures against it). Every part that has a compiled kernel takes the same argument.
    """
    name = resolve_backend(backend, cloud.means.device)
    world_to_camera = world_to_camera.to(cloud.means.device)  # a host pose (:mod:`rrto_slam.devices`)
    if name == "gsplat":
        if sort_depths is not None:
            raise ValueError("the gsplat backend sorts by camera depth itself; sort_depths is not supported")
        out = _render_gsplat(cloud, camera, world_to_camera, near)
    else:
        fast = name == "cpu" and compiled and not _needs_pytorch_projection(cloud, world_to_camera)
        splats = (project_cpu if fast else project)(cloud, camera, world_to_camera, near=near)
        order = splats.depths if sort_depths is None else sort_depths[splats.index]
        bins = bin_splats(
            splats.means2d.detach().cpu().numpy(), splats.radii.cpu().numpy(), order.detach().cpu().numpy(),
            camera.width, camera.height, tile_size or DEFAULT_TILE_SIZE[name],
        )
        if name == "cpu":
            from rrto_slam.render.composite_cpu import composite_cpu as composite
        else:
            composite = composite_torch
        rgb, depth, alpha = composite(splats.means2d, splats.conics, splats.opacities, splats.colors,
                                      splats.depths, bins, camera.width, camera.height)
        if fast:  # the compiled projection works in float64; the caller gets the cloud's dtype as always
            dtype = cloud.means.dtype
            rgb, depth, alpha = rgb.to(dtype), depth.to(dtype), alpha.to(dtype)
        out = RenderOutput(rgb, depth, alpha, splats)
    if background is not None:
        out.rgb = out.rgb + (1 - out.alpha)[..., None] * background.to(out.rgb)
    return out


def _needs_pytorch_projection(cloud: GaussianCloud, world_to_camera: Tensor) -> bool:
    """Gradients the compiled projection does not give: to the pose, and to the means through the view directions
    of spherical-harmonic colours."""
    if not torch.is_grad_enabled():
        return False
    return world_to_camera.requires_grad or (cloud.sh_rest is not None and cloud.means.requires_grad)


def render_pose_jacobian(
    cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, *, sort_depths: Tensor | None = None,
    near: float = 0.01, tile_size: int | None = None, compiled: bool = True,
) -> tuple[RenderOutput, Tensor]:
    """The render (colour, depth and alpha, float64, no splats) and the colour's Jacobian (H, W, 3, 6) w.r.t. a left
    perturbation ``exp(xi) @ world_to_camera``, xi = [omega, v], in one forward-mode pass of the ``cpu`` compositor.

    The Jacobian carries the motion of the splat centres on the image, which is what moves texture; the change
    of each splat's 2D shape with the pose (a second-order effect for small splats) is left out. Float64, no
    autograd. Used by the Gauss-Newton tracker in place of finite differences.
    """
    from rrto_slam.render.composite_cpu import composite_cpu_pose_jvp

    with torch.no_grad():
        if compiled:  # else the projection and tangents in PyTorch (:func:`render`)
            splats = project_cpu(cloud, camera, world_to_camera, near=near)
            tangents = torch.from_numpy(pose_tangents(cloud, camera, world_to_camera, splats.index))
        else:
            splats = project(cloud, camera, world_to_camera, near=near)
            tangents = _pose_tangents_reference(cloud, camera, world_to_camera, splats.index)
        order = splats.depths if sort_depths is None else sort_depths[splats.index]
        bins = bin_splats(splats.means2d.cpu().numpy(), splats.radii.cpu().numpy(), order.cpu().numpy(),
                          camera.width, camera.height, tile_size or DEFAULT_TILE_SIZE["cpu"])
        rgb, depth, alpha, jac = composite_cpu_pose_jvp(splats.means2d, splats.conics, splats.opacities, splats.colors,
                                                        splats.depths, tangents.reshape(-1, 2, 6), bins, camera.width,
                                                        camera.height)
        return RenderOutput(rgb, depth, alpha), jac


def _pose_tangents_reference(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor,
                             index: Tensor) -> Tensor:
    """PyTorch reference of :func:`~rrto_slam.render.projection_cpu.pose_tangents`: (M, 2, 6) image motion
    d (u, v) / d xi of the centres of Gaussians ``index``."""
    w2c = world_to_camera.to(torch.float64)
    p = cloud.means[index].to(torch.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    x, y, z = p.unbind(-1)
    # d p / d xi for p' = p + omega x p + v:  d p / d omega_i = e_i x p,  d p / d v_i = e_i
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    dp = torch.stack([
        torch.stack([zero, z, -y, one, zero, zero], -1),  # d x / d xi
        torch.stack([-z, zero, x, zero, one, zero], -1),  # d y / d xi
        torch.stack([y, -x, zero, zero, zero, one], -1),  # d z / d xi
    ], 1)  # (M, 3, 6)
    inv_z = 1.0 / z
    du = camera.fx * (dp[:, 0] * inv_z[:, None] - (x * inv_z * inv_z)[:, None] * dp[:, 2])
    dv = camera.fy * (dp[:, 1] * inv_z[:, None] - (y * inv_z * inv_z)[:, None] * dp[:, 2])
    return torch.stack([du, dv], 1)


def _render_gsplat(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, near: float) -> RenderOutput:
    from gsplat import rasterization

    dev, dtype = cloud.means.device, cloud.means.dtype
    # gsplat puts pixel centres at +0.5; rrto-slam (OpenCV) at integers.
    k = torch.tensor([[camera.fx, 0, camera.cx + 0.5], [0, camera.fy, camera.cy + 0.5], [0, 0, 1]],
                     dtype=dtype, device=dev)
    colors = cloud.colors
    sh_degree = None
    if cloud.sh_rest is not None:
        colors = torch.cat([((cloud.colors - 0.5) / SH_C0)[:, None], cloud.sh_rest], dim=1)
        sh_degree = cloud.sh_degree
    img, alpha, _ = rasterization(
        cloud.means, cloud.quats, torch.exp(cloud.log_scales), torch.sigmoid(cloud.opacity_logits), colors,
        world_to_camera.to(dtype)[None], k[None], camera.width, camera.height, near_plane=near,
        eps2d=EPS_2D, sh_degree=sh_degree, render_mode="RGB+D", packed=False,
    )
    return RenderOutput(img[0, ..., :3], img[0, ..., 3], alpha[0, ..., 0], None)


__all__ = [
    "BACKENDS", "GaussianCloud", "RenderOutput", "Splats", "TileBins", "bin_splats",
    "gsplat_available", "project", "render", "render_pose_jacobian", "resolve_backend",
]
