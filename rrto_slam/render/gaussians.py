"""The Gaussian cloud: the scene representation every stage shares."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from rrto_slam.devices import HOST

Tensor = torch.Tensor

SH_C0 = 0.28209479177387814  # Y_0^0; 3DGS stores colour as f_dc with rgb = SH_C0 * f_dc + 0.5


@dataclass
class GaussianCloud:
    """N anisotropic 3D Gaussians in world coordinates.

    Attributes:
        means: (N, 3) centres, world frame.
        quats: (N, 4) rotations as quaternions in (w, x, y, z) order (3DGS / gsplat order); need not be unit.
        log_scales: (N, 3) log of the standard deviations along the rotated axes.
        opacity_logits: (N,) pre-sigmoid opacities.
        colors: (N, 3) base RGB (the view-independent, degree-0 part), nominally in [0, 1].
        sh_rest: optional (N, K - 1, 3) higher-order spherical-harmonic coefficients, K = (degree + 1)^2,
            in 3DGS's f_rest layout; they add a view-dependent term to ``colors``.
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    colors: Tensor
    sh_rest: Tensor | None = None

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {
            "means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "colors": (n, 3)
        }
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                got = tuple(getattr(self, name).shape)
                raise ValueError(f"GaussianCloud.{name} must have shape {shape}, got {got}")
        if self.sh_rest is not None and (self.sh_rest.shape[0] != n or self.sh_rest.shape[2] != 3):
            raise ValueError(f"GaussianCloud.sh_rest must be (N, K-1, 3), got {tuple(self.sh_rest.shape)}")

    # -- construction -----------------------------------------------------------------------------------------
    @classmethod
    def from_points(
        cls, points: Tensor, colors: Tensor, scales: Tensor, opacity: float = 0.9
    ) -> GaussianCloud:
        """Isotropic Gaussians: ``points`` (N, 3) world, ``colors`` (N, 3), ``scales`` (N,) standard deviations."""
        n = points.shape[0]
        dtype, dev = points.dtype, points.device
        quats = torch.zeros(n, 4, dtype=dtype, device=dev)
        quats[:, 0] = 1
        log_scales = torch.log(scales.to(dtype)).reshape(n, 1).expand(n, 3).clone()
        logit = float(torch.logit(torch.tensor(opacity, dtype=dtype, device=HOST)))
        return cls(points.clone(), quats, log_scales, torch.full((n,), logit, dtype=dtype, device=dev),
                   colors.to(dtype).clone())

    # -- views ---------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def scales(self) -> Tensor:
        return torch.exp(self.log_scales)

    @property
    def sh_degree(self) -> int:
        if self.sh_rest is None:
            return 0
        return int(round((self.sh_rest.shape[1] + 1) ** 0.5)) - 1

    def tensors(self) -> dict[str, Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def map(self, fn) -> GaussianCloud:
        """A new cloud with ``fn`` applied to every tensor (``detach``, ``clone``, ``.to(device)``...)."""
        return GaussianCloud(**{k: fn(v) for k, v in self.tensors().items()})

    def detach(self) -> GaussianCloud:
        return self.map(lambda t: t.detach())

    def clone(self) -> GaussianCloud:
        return self.map(lambda t: t.detach().clone())

    def to(self, *args, **kwargs) -> GaussianCloud:
        return self.map(lambda t: t.to(*args, **kwargs))

    def select(self, index: Tensor) -> GaussianCloud:
        """The Gaussians picked by a boolean mask or an index tensor over N."""
        return self.map(lambda t: t[index])

    @staticmethod
    def cat(clouds: list[GaussianCloud]) -> GaussianCloud:
        keys = clouds[0].tensors().keys()
        return GaussianCloud(**{k: torch.cat([c.tensors()[k] for c in clouds]) for k in keys})

    def requires_grad_(self, flag: bool = True, names: tuple[str, ...] | None = None) -> GaussianCloud:
        for k, v in self.tensors().items():
            if names is None or k in names:
                v.requires_grad_(flag)
        return self


def lift_rgbd(rgb: Tensor, depth: Tensor, camera, camera_to_world: Tensor | None = None,
              opacity: float = 0.9, mask: Tensor | None = None, scale_factor: float = 1.0) -> GaussianCloud:
    """One isotropic Gaussian per pixel, back-projected from a depth map (docs/design.md section 1, step 1).

    Args:
        rgb: (H, W, 3) colours in [0, 1]; ``depth``: (H, W) z-depth, every pixel used must be > 0.
        camera: :class:`~rrto_slam.camera.Intrinsics` of the image.
        camera_to_world: (4, 4) pose of the image; identity (camera frame) when omitted.
        mask: optional (H, W) bool, the pixels to lift.
    Scale: ``scale_factor`` times the pixel footprint ``depth / mean(fx, fy)``; at 1 neighbouring splats overlap
    by about a pixel, smaller values blend less across depth edges and slanted surfaces.
    """
    pts = camera.backproject_depth(depth)
    if camera_to_world is not None:
        c2w = camera_to_world.to(pts)
        pts = pts @ c2w[:3, :3].T + c2w[:3, 3]
    scales = scale_factor * depth / camera.focal
    sel = (depth > 0) if mask is None else (mask & (depth > 0))
    return GaussianCloud.from_points(pts[sel], rgb.to(pts.dtype)[sel], scales[sel], opacity)
