"""Compiled projection for renders that need no gradient (Numba), the same rules as :func:`projection.project`.

Tracking, the Gauss-Newton window and every score of a candidate pose render a frozen model many times per
frame; there PyTorch's per-operation overhead made the projection of 20,000 Gaussians cost more than compositing
them (4 ms against 3 ms at 160x120). This kernel does the same arithmetic in one parallel pass, in float64.
:func:`projection.project` stays the reference (and the path for every render that needs gradients); the tests
compare the two.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.render.composite import ALPHA_MIN
from rrto_slam.render.gaussians import GaussianCloud
from rrto_slam.render.projection import EPS_2D, FRUSTUM_SLACK, Splats, sh_colors

Tensor = torch.Tensor


@numba.njit(parallel=True, cache=True, nogil=True)
def _project_kernel(means, quats, log_scales, opacity_logits, w2c, fx, fy, cx, cy, width, height, near,
                    lim_x, lim_y, out):
    """``out`` (N, 9): u, v, conic a, b, c, z, radius, opacity, keep (1.0 / 0.0) per Gaussian."""
    n = means.shape[0]
    for i in numba.prange(n):
        out[i, 8] = 0.0
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        z = w2c[2, 0] * mx + w2c[2, 1] * my + w2c[2, 2] * mz + w2c[2, 3]
        if not z > near:
            continue
        x = w2c[0, 0] * mx + w2c[0, 1] * my + w2c[0, 2] * mz + w2c[0, 3]
        y = w2c[1, 0] * mx + w2c[1, 1] * my + w2c[1, 2] * mz + w2c[1, 3]
        inv_z = 1.0 / z
        u = fx * x * inv_z + cx
        v = fy * y * inv_z + cy
        tx = min(max(x * inv_z, -lim_x), lim_x) * z
        ty = min(max(y * inv_z, -lim_y), lim_y) * z
        j00 = fx * inv_z
        j02 = -fx * tx * inv_z * inv_z
        j11 = fy * inv_z
        j12 = -fy * ty * inv_z * inv_z
        # rotation of the Gaussian from its (w, x, y, z) quaternion, any norm
        qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qn = max(qn, 1e-12)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qz * qw)
        r02 = 2 * (qx * qz + qy * qw)
        r10 = 2 * (qx * qy + qz * qw)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qx * qw)
        r20 = 2 * (qx * qz - qy * qw)
        r21 = 2 * (qy * qz + qx * qw)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        s0 = math.exp(log_scales[i, 0])
        s1 = math.exp(log_scales[i, 1])
        s2 = math.exp(log_scales[i, 2])
        # m = R_g diag(s); a = J W (2 x 3) with W the camera rotation; tm = a m; cov = tm tm^T
        a00 = j00 * w2c[0, 0] + j02 * w2c[2, 0]
        a01 = j00 * w2c[0, 1] + j02 * w2c[2, 1]
        a02 = j00 * w2c[0, 2] + j02 * w2c[2, 2]
        a10 = j11 * w2c[1, 0] + j12 * w2c[2, 0]
        a11 = j11 * w2c[1, 1] + j12 * w2c[2, 1]
        a12 = j11 * w2c[1, 2] + j12 * w2c[2, 2]
        t00 = (a00 * r00 + a01 * r10 + a02 * r20) * s0
        t01 = (a00 * r01 + a01 * r11 + a02 * r21) * s1
        t02 = (a00 * r02 + a01 * r12 + a02 * r22) * s2
        t10 = (a10 * r00 + a11 * r10 + a12 * r20) * s0
        t11 = (a10 * r01 + a11 * r11 + a12 * r21) * s1
        t12 = (a10 * r02 + a11 * r12 + a12 * r22) * s2
        ca = t00 * t00 + t01 * t01 + t02 * t02 + EPS_2D
        cb = t00 * t10 + t01 * t11 + t02 * t12
        cc = t10 * t10 + t11 * t11 + t12 * t12 + EPS_2D
        det = ca * cc - cb * cb
        mid = 0.5 * (ca + cc)
        lam = mid + math.sqrt(max(mid * mid - det, 0.1))
        op = 1.0 / (1.0 + math.exp(-opacity_logits[i]))
        extent = math.sqrt(2.0 * math.log(max(op / ALPHA_MIN, 1.0)))
        radius = math.ceil(extent * math.sqrt(lam))
        if not (det > 0 and radius > 0 and u + radius >= -0.5 and u - radius <= width - 0.5
                and v + radius >= -0.5 and v - radius <= height - 0.5):
            continue
        out[i, 0] = u
        out[i, 1] = v
        out[i, 2] = cc / det
        out[i, 3] = -cb / det
        out[i, 4] = ca / det
        out[i, 5] = z
        out[i, 6] = radius
        out[i, 7] = op
        out[i, 8] = 1.0


def _f64(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float64).cpu().numpy())


def project_cpu(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, near: float = 0.01) -> Splats:
    """:func:`~rrto_slam.render.projection.project` without autograd: float64 splats of the Gaussians that can
    touch the image (same selection rules). Spherical-harmonic colours are evaluated for the kept ones only."""
    n = len(cloud)
    out = np.empty((n, 9))
    lim_x = FRUSTUM_SLACK * (0.5 * camera.width / camera.fx)
    lim_y = FRUSTUM_SLACK * (0.5 * camera.height / camera.fy)
    w2c = _f64(world_to_camera)
    _project_kernel(_f64(cloud.means), _f64(cloud.quats), _f64(cloud.log_scales), _f64(cloud.opacity_logits), w2c,
                    float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), camera.width,
                    camera.height, near, lim_x, lim_y, out)
    index = np.flatnonzero(out[:, 8] > 0.5)
    sel = torch.from_numpy(out[index])
    index_t = torch.from_numpy(index)
    colors = cloud.colors.detach()[index_t].to(torch.float64)
    if cloud.sh_rest is not None:
        rot, trans = torch.from_numpy(w2c[:3, :3]), torch.from_numpy(w2c[:3, 3])
        dirs = cloud.means.detach()[index_t].to(torch.float64) + rot.T @ trans
        dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True).clamp_min(1e-12)
        colors = sh_colors(colors, cloud.sh_rest.detach()[index_t].to(torch.float64), dirs)
    return Splats(index=index_t, means2d=sel[:, 0:2], conics=sel[:, 2:5], depths=sel[:, 5],
                  radii=sel[:, 6].to(torch.int64), opacities=sel[:, 7], colors=colors)


@numba.njit(parallel=True, cache=True, nogil=True)
def _pose_tangent_kernel(means, index, w2c, fx, fy, out):
    """``out`` (M, 12): d u / d xi_j (j < 6) then d v / d xi_j for a left perturbation xi = [omega, v] of the pose,
    at the centres of the Gaussians ``index``: d p / d omega_i = e_i x p, d p / d v_i = e_i."""
    for k in numba.prange(index.shape[0]):
        i = index[k]
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        x = w2c[0, 0] * mx + w2c[0, 1] * my + w2c[0, 2] * mz + w2c[0, 3]
        y = w2c[1, 0] * mx + w2c[1, 1] * my + w2c[1, 2] * mz + w2c[1, 3]
        z = w2c[2, 0] * mx + w2c[2, 1] * my + w2c[2, 2] * mz + w2c[2, 3]
        iz = 1.0 / z
        xz = x * iz * iz
        yz = y * iz * iz
        # rows of d p / d xi: dx = [0, z, -y, 1, 0, 0], dy = [-z, 0, x, 0, 1, 0], dz = [y, -x, 0, 0, 0, 1]
        out[k, 0] = fx * (0.0 - xz * y)
        out[k, 1] = fx * (z * iz - xz * (-x))
        out[k, 2] = fx * (-y * iz)
        out[k, 3] = fx * iz
        out[k, 4] = 0.0
        out[k, 5] = fx * (-xz)
        out[k, 6] = fy * (-z * iz - yz * y)
        out[k, 7] = fy * (0.0 - yz * (-x))
        out[k, 8] = fy * (x * iz)
        out[k, 9] = 0.0
        out[k, 10] = fy * iz
        out[k, 11] = fy * (-yz)


def pose_tangents(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, index: Tensor) -> np.ndarray:
    """(M, 12) image motion of the centres of Gaussians ``index`` per pose direction: d u / d xi then d v / d xi."""
    out = np.empty((index.shape[0], 12))
    _pose_tangent_kernel(_f64(cloud.means), np.ascontiguousarray(index.cpu().numpy()), _f64(world_to_camera),
                         float(camera.fx), float(camera.fy), out)
    return out
