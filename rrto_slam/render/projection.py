"""Projection of 3D Gaussians to 2D splats (EWA splatting), in PyTorch so pose gradients come from autograd.

Pixel convention as :mod:`rrto_slam.camera`: pixel centres at integer image coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.geometry import quat_to_rotmat
from rrto_slam.render.composite import ALPHA_MIN
from rrto_slam.render.gaussians import GaussianCloud

Tensor = torch.Tensor

EPS_2D = 0.3  # low-pass dilation of every 2D covariance (pixels^2), as 3DGS / gsplat
FRUSTUM_SLACK = 1.3  # the Jacobian is evaluated with x/z, y/z clamped to 1.3 x the half field of view (3DGS)

_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


@dataclass
class Splats:
    """Projected Gaussians, only those that can touch the image.

    Attributes:
        index: (M,) indices into the cloud.
        means2d: (M, 2) pixel coordinates (u, v) of the centres.
        conics: (M, 3) upper triangle (a, b, c) of the inverse 2D covariance: power = -(a dx^2 + c dy^2)/2 - b dx dy.
        depths: (M,) camera-frame z.
        radii: (M,) integer pixel radius beyond which the splat's alpha is below 1/255 (detached).
        opacities: (M,) in (0, 1).
        colors: (M, 3) view-dependent RGB.
    """

    index: Tensor
    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    opacities: Tensor
    colors: Tensor


def quat_wxyz_to_rotmat(q: Tensor) -> Tensor:
    """(N, 4) quaternions in (w, x, y, z) order, any norm -> (N, 3, 3) rotation matrices."""
    return quat_to_rotmat(q[..., [1, 2, 3, 0]] / torch.linalg.norm(q, dim=-1, keepdim=True).clamp_min(1e-12))


def sh_colors(colors: Tensor, sh_rest: Tensor | None, dirs: Tensor) -> Tensor:
    """RGB (M, 3) = ``colors`` + the degree 1-3 spherical-harmonic terms along unit view directions ``dirs``."""
    if sh_rest is None:
        return colors
    k = sh_rest.shape[1]
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = colors
    if k >= 3:
        out = out - _SH_C1 * y * sh_rest[:, 0] + _SH_C1 * z * sh_rest[:, 1] - _SH_C1 * x * sh_rest[:, 2]
    if k >= 8:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out = (out + _SH_C2[0] * xy * sh_rest[:, 3] + _SH_C2[1] * yz * sh_rest[:, 4]
               + _SH_C2[2] * (2 * zz - xx - yy) * sh_rest[:, 5] + _SH_C2[3] * xz * sh_rest[:, 6]
               + _SH_C2[4] * (xx - yy) * sh_rest[:, 7])
        if k >= 15:
            out = (out + _SH_C3[0] * y * (3 * xx - yy) * sh_rest[:, 8] + _SH_C3[1] * xy * z * sh_rest[:, 9]
                   + _SH_C3[2] * y * (4 * zz - xx - yy) * sh_rest[:, 10]
                   + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh_rest[:, 11]
                   + _SH_C3[4] * x * (4 * zz - xx - yy) * sh_rest[:, 12]
                   + _SH_C3[5] * z * (xx - yy) * sh_rest[:, 13] + _SH_C3[6] * x * (xx - 3 * yy) * sh_rest[:, 14])
    return out


def project(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, near: float = 0.01) -> Splats:
    """Project ``cloud`` into ``camera`` at pose ``world_to_camera`` (4, 4).

    Gaussians behind ``near``, with a degenerate 2D covariance, or whose footprint misses the image are
    dropped. Everything returned except ``index`` and ``radii`` is differentiable w.r.t. the cloud and the pose.
    """
    dtype = cloud.means.dtype
    w2c = world_to_camera.to(dtype)
    rot, trans = w2c[:3, :3], w2c[:3, 3]
    with torch.no_grad():
        z_all = cloud.means @ rot[2] + trans[2]
        keep = torch.nonzero(z_all > near).squeeze(1)
    means = cloud.means[keep]
    p = means @ rot.T + trans
    x, y, z = p.unbind(-1)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    inv_z = 1.0 / z
    u = fx * x * inv_z + cx
    v = fy * y * inv_z + cy

    # EWA: cov2d = J W cov3d W^T J^T, with the Jacobian evaluated at a frustum-clamped point.
    lim_x = FRUSTUM_SLACK * (0.5 * camera.width / fx)
    lim_y = FRUSTUM_SLACK * (0.5 * camera.height / fy)
    tx = torch.clamp(x * inv_z, -lim_x, lim_x) * z
    ty = torch.clamp(y * inv_z, -lim_y, lim_y) * z
    zero = torch.zeros_like(z)
    jac = torch.stack(
        [fx * inv_z, zero, -fx * tx * inv_z * inv_z, zero, fy * inv_z, -fy * ty * inv_z * inv_z], dim=-1
    ).reshape(-1, 2, 3)
    rg = quat_wxyz_to_rotmat(cloud.quats[keep])
    m = rg * torch.exp(cloud.log_scales[keep])[:, None, :]  # R_g diag(s)
    tm = (jac @ rot) @ m  # (M, 2, 3)
    cov = tm @ tm.transpose(1, 2)
    a = cov[:, 0, 0] + EPS_2D
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + EPS_2D
    det = a * c - b * b
    with torch.no_grad():
        # Footprint: the distance along the major axis where opacity * exp(power) falls to ALPHA_MIN, so no
        # pixel outside it is ever drawn and the image does not depend on the tiling (a fixed 3 sigma would cut
        # splats off between 3 and 3.33 sigma, differently for each tile layout).
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        op = torch.sigmoid(cloud.opacity_logits[keep])
        extent = torch.sqrt(2.0 * torch.log(torch.clamp(op / ALPHA_MIN, min=1.0)))
        radii = torch.ceil(extent * torch.sqrt(lam))
        ok = (
            (det > 0) & (radii > 0)
            & (u + radii >= -0.5) & (u - radii <= camera.width - 0.5)
            & (v + radii >= -0.5) & (v - radii <= camera.height - 0.5)
        )
        sel = torch.nonzero(ok).squeeze(1)
    det = det[sel]
    conics = torch.stack([c[sel] / det, -b[sel] / det, a[sel] / det], dim=-1)
    index = keep[sel]
    colors = cloud.colors[index]
    if cloud.sh_rest is not None:
        cam_center = -(rot.T @ trans)
        dirs = cloud.means[index] - cam_center
        dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True).clamp_min(1e-12)
        colors = sh_colors(colors, cloud.sh_rest[index], dirs)
    return Splats(
        index=index,
        means2d=torch.stack([u[sel], v[sel]], dim=-1),
        conics=conics,
        depths=z[sel],
        radii=radii[sel].to(torch.int64),
        opacities=torch.sigmoid(cloud.opacity_logits[index]),
        colors=colors,
    )
