"""Compiled projection (Numba), the same rules as :func:`projection.project`.

Every stage renders tens of thousands of Gaussians many times per frame; there PyTorch's per-operation overhead
made the projection cost more than the compositing (4 ms against 3 ms for 20,000 Gaussians at 160x120, and 6 ms
with its backward). These kernels do the same arithmetic in one parallel pass each, in float64, with a hand-written
backward to the Gaussians' parameters. Pose gradients stay with :func:`projection.project`, the reference the tests
compare against.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rrto_slam import restore_torch_threads
from rrto_slam.camera import Intrinsics
from rrto_slam.render.composite import ALPHA_MIN
from rrto_slam.render.gaussians import GaussianCloud
from rrto_slam.render.projection import EPS_2D, FRUSTUM_SLACK, Splats, sh_colors

Tensor = torch.Tensor

_CHUNK = 256  # Gaussians per parallel work item of the backward kernel
_PROJECTED_GRADS = np.array([0, 1, 2, 3, 4, 5, 7])  # the splat columns with a gradient: mean2d, conic, depth, opacity


@numba.njit(cache=True, inline="always")
def _to_camera(w2c, means, i):
    """Camera coordinates of Gaussian i's centre under the world-to-camera pose ``w2c`` (4, 4)."""
    mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
    return (w2c[0, 0] * mx + w2c[0, 1] * my + w2c[0, 2] * mz + w2c[0, 3],
            w2c[1, 0] * mx + w2c[1, 1] * my + w2c[1, 2] * mz + w2c[1, 3],
            w2c[2, 0] * mx + w2c[2, 1] * my + w2c[2, 2] * mz + w2c[2, 3])


@numba.njit(cache=True, inline="always")
def _ewa_jacobian(x, y, z, fx, fy, lim_x, lim_y):
    """1 / z and the non-zero entries j00, j02, j11, j12 of the projection's Jacobian at camera point (x, y, z),
    its off-centre terms clamped to the frustum slack (as 3DGS does)."""
    inv_z = 1.0 / z
    tx = min(max(x * inv_z, -lim_x), lim_x) * z
    ty = min(max(y * inv_z, -lim_y), lim_y) * z
    return inv_z, fx * inv_z, -fx * tx * inv_z * inv_z, fy * inv_z, -fy * ty * inv_z * inv_z


@numba.njit(cache=True, inline="always")
def _rotation(quats, i):
    """Rotation matrix (row-major, 9 values) of Gaussian i's (w, x, y, z) quaternion, any norm."""
    qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qn = max(qn, 1e-12)
    qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
    return (1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw),
            2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw),
            2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy))


@numba.njit(cache=True, inline="always")
def _write_splat(out, i, u, v, z, t00, t01, t02, t10, t11, t12, logit, width, height):
    """Row i of the projection from the splat centre (u, v), depth z, ``T`` = J W R diag(s) and the opacity logit:
    conic, footprint radius and opacity, and keep = 1.0 where the splat can touch the image (else the row stays
    unkept)."""
    ca = t00 * t00 + t01 * t01 + t02 * t02 + EPS_2D
    cb = t00 * t10 + t01 * t11 + t02 * t12
    cc = t10 * t10 + t11 * t11 + t12 * t12 + EPS_2D
    det = ca * cc - cb * cb
    mid = 0.5 * (ca + cc)
    lam = mid + math.sqrt(max(mid * mid - det, 0.1))
    op = 1.0 / (1.0 + math.exp(-logit))
    extent = math.sqrt(2.0 * math.log(max(op / ALPHA_MIN, 1.0)))
    radius = math.ceil(extent * math.sqrt(lam))
    if not (det > 0 and radius > 0 and u + radius >= -0.5 and u - radius <= width - 0.5
            and v + radius >= -0.5 and v - radius <= height - 0.5):
        return
    out[i, 0] = u
    out[i, 1] = v
    out[i, 2] = cc / det
    out[i, 3] = -cb / det
    out[i, 4] = ca / det
    out[i, 5] = z
    out[i, 6] = radius
    out[i, 7] = op
    out[i, 8] = 1.0


@numba.njit(parallel=True, cache=True, nogil=True)
def _project_kernel(means, quats, log_scales, opacity_logits, w2c, fx, fy, cx, cy, width, height, near,
                    lim_x, lim_y, out):
    """``out`` (N, 9): u, v, conic a, b, c, z, radius, opacity, keep (1.0 / 0.0) per Gaussian."""
    n = means.shape[0]
    for i in numba.prange(n):
        out[i, 8] = 0.0
        x, y, z = _to_camera(w2c, means, i)
        if not z > near:
            continue
        inv_z, j00, j02, j11, j12 = _ewa_jacobian(x, y, z, fx, fy, lim_x, lim_y)
        u = fx * x * inv_z + cx
        v = fy * y * inv_z + cy
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(quats, i)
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
        _write_splat(out, i, u, v, z, t00, t01, t02, t10, t11, t12, opacity_logits[i], width, height)


@numba.njit(cache=True, inline="always")
def _covariance_backward(a, m, g0, g1, g2, t, g_t, g_m):
    """The EWA covariance ``T T^T + eps I`` (``T = A M``) of one Gaussian and its conic ``(c, -b, a) / det``, walked
    back: from dL/d(conic a, b, c) = ``g0, g1, g2`` it fills ``t`` (2, 3) = T, ``g_t`` = dL/dT and ``g_m`` (3, 3) =
    dL/dM; dL/dA is ``g_t M^T``, left to the caller."""
    t[:, :] = 0.0
    for r in range(2):
        for b in range(3):
            for c in range(3):
                t[r, b] += a[r, c] * m[c, b]
    ca = t[0, 0] * t[0, 0] + t[0, 1] * t[0, 1] + t[0, 2] * t[0, 2] + EPS_2D
    cb = t[0, 0] * t[1, 0] + t[0, 1] * t[1, 1] + t[0, 2] * t[1, 2]
    cc = t[1, 0] * t[1, 0] + t[1, 1] * t[1, 1] + t[1, 2] * t[1, 2] + EPS_2D
    det = ca * cc - cb * cb
    d2 = det * det
    g_ca = (-g0 * cc * cc + g1 * cb * cc - g2 * cb * cb) / d2
    g_cb = (2 * g0 * cb * cc - g1 * (det + 2 * cb * cb) + 2 * g2 * ca * cb) / d2
    g_cc = (-g0 * cb * cb + g1 * cb * ca - g2 * ca * ca) / d2
    for b in range(3):
        g_t[0, b] = 2 * g_ca * t[0, b] + g_cb * t[1, b]
        g_t[1, b] = 2 * g_cc * t[1, b] + g_cb * t[0, b]
    g_m[:, :] = 0.0
    for r in range(2):
        for c in range(3):
            for b in range(3):
                g_m[c, b] += a[r, c] * g_t[r, b]


@numba.njit(parallel=True, cache=True, nogil=True)
def _project_backward_kernel(means, quats, log_scales, opacity_logits, w2c, fx, fy, lim_x, lim_y, index, g,
                             g_means, g_quats, g_log_scales, g_logits):
    """Chain rule of :func:`_project_kernel` for the kept Gaussians ``index``: ``g`` (M, 7) holds dL/d(u, v, conic
    a, b, c, z, opacity); writes dL/d(means, quats, log_scales, opacity_logits) of those Gaussians (the pose is a
    constant here). The footprint radius carries no gradient, as in the PyTorch projection."""
    # scratch matrices once per chunk of Gaussians: allocating them per Gaussian cost more than the arithmetic
    n = index.shape[0]
    for chunk in numba.prange((n + _CHUNK - 1) // _CHUNK):
        rg = np.empty((3, 3))
        sc = np.empty(3)
        a = np.empty((2, 3))
        m = np.empty((3, 3))
        t = np.empty((2, 3))
        g_t = np.empty((2, 3))
        g_a = np.empty((2, 3))
        g_m = np.empty((3, 3))
        g_r = np.empty((3, 3))
        for k in range(chunk * _CHUNK, min(n, (chunk + 1) * _CHUNK)):
            i = index[k]
            x, y, z = _to_camera(w2c, means, i)
            inv_z = 1.0 / z
            rx = x * inv_z
            ry = y * inv_z
            clx = min(max(rx, -lim_x), lim_x)
            cly = min(max(ry, -lim_y), lim_y)
            j00 = fx * inv_z
            j02 = -fx * clx * inv_z
            j11 = fy * inv_z
            j12 = -fy * cly * inv_z
            qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
            qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
            w_, x_, y_, z_ = qw / qn, qx / qn, qy / qn, qz / qn
            rg[0, 0] = 1 - 2 * (y_ * y_ + z_ * z_)
            rg[0, 1] = 2 * (x_ * y_ - z_ * w_)
            rg[0, 2] = 2 * (x_ * z_ + y_ * w_)
            rg[1, 0] = 2 * (x_ * y_ + z_ * w_)
            rg[1, 1] = 1 - 2 * (x_ * x_ + z_ * z_)
            rg[1, 2] = 2 * (y_ * z_ - x_ * w_)
            rg[2, 0] = 2 * (x_ * z_ - y_ * w_)
            rg[2, 1] = 2 * (y_ * z_ + x_ * w_)
            rg[2, 2] = 1 - 2 * (x_ * x_ + y_ * y_)
            for b in range(3):
                sc[b] = math.exp(log_scales[i, b])
            for c in range(3):
                a[0, c] = j00 * w2c[0, c] + j02 * w2c[2, c]
                a[1, c] = j11 * w2c[1, c] + j12 * w2c[2, c]
            for r in range(3):
                for b in range(3):
                    m[r, b] = rg[r, b] * sc[b]
            _covariance_backward(a, m, g[k, 2], g[k, 3], g[k, 4], t, g_t, g_m)
            # T = A M
            g_a[:, :] = 0.0
            for r in range(2):
                for c in range(3):
                    for b in range(3):
                        g_a[r, c] += g_t[r, b] * m[c, b]
            # M = R_g diag(s)
            for b in range(3):
                g_s = 0.0
                for r in range(3):
                    g_s += g_m[r, b] * rg[r, b]
                    g_r[r, b] = g_m[r, b] * sc[b]
                g_log_scales[i, b] = g_s * sc[b]
            # rotation of the unit quaternion, then its normalisation
            gw = 2 * (-z_ * g_r[0, 1] + y_ * g_r[0, 2] + z_ * g_r[1, 0] - x_ * g_r[1, 2] - y_ * g_r[2, 0]
                      + x_ * g_r[2, 1])
            gx = 2 * (y_ * g_r[0, 1] + z_ * g_r[0, 2] + y_ * g_r[1, 0] - 2 * x_ * g_r[1, 1] - w_ * g_r[1, 2]
                      + z_ * g_r[2, 0] + w_ * g_r[2, 1] - 2 * x_ * g_r[2, 2])
            gy = 2 * (-2 * y_ * g_r[0, 0] + x_ * g_r[0, 1] + w_ * g_r[0, 2] + x_ * g_r[1, 0] + z_ * g_r[1, 2]
                      - w_ * g_r[2, 0] + z_ * g_r[2, 1] - 2 * y_ * g_r[2, 2])
            gz = 2 * (-2 * z_ * g_r[0, 0] - w_ * g_r[0, 1] + x_ * g_r[0, 2] + w_ * g_r[1, 0] - 2 * z_ * g_r[1, 1]
                      + y_ * g_r[1, 2] + x_ * g_r[2, 0] + y_ * g_r[2, 1])
            dot = w_ * gw + x_ * gx + y_ * gy + z_ * gz
            g_quats[i, 0] = (gw - w_ * dot) / qn
            g_quats[i, 1] = (gx - x_ * dot) / qn
            g_quats[i, 2] = (gy - y_ * dot) / qn
            g_quats[i, 3] = (gz - z_ * dot) / qn
            # A = J W: only J's four non-zero entries depend on the point
            g_j00 = g_a[0, 0] * w2c[0, 0] + g_a[0, 1] * w2c[0, 1] + g_a[0, 2] * w2c[0, 2]
            g_j02 = g_a[0, 0] * w2c[2, 0] + g_a[0, 1] * w2c[2, 1] + g_a[0, 2] * w2c[2, 2]
            g_j11 = g_a[1, 0] * w2c[1, 0] + g_a[1, 1] * w2c[1, 1] + g_a[1, 2] * w2c[1, 2]
            g_j12 = g_a[1, 0] * w2c[2, 0] + g_a[1, 1] * w2c[2, 1] + g_a[1, 2] * w2c[2, 2]
            iz2 = inv_z * inv_z
            g_x = g[k, 0] * fx * inv_z
            g_y = g[k, 1] * fy * inv_z
            g_z = (-g[k, 0] * fx * x - g[k, 1] * fy * y) * iz2 + g[k, 5]
            g_z += (-g_j00 * fx - g_j11 * fy + g_j02 * fx * clx + g_j12 * fy * cly) * iz2
            if -lim_x <= rx <= lim_x:  # the clamp passes the gradient inside its range only
                g_cl = -g_j02 * fx * inv_z
                g_x += g_cl * inv_z
                g_z -= g_cl * x * iz2
            if -lim_y <= ry <= lim_y:
                g_cl = -g_j12 * fy * inv_z
                g_y += g_cl * inv_z
                g_z -= g_cl * y * iz2
            for c in range(3):
                g_means[i, c] = w2c[0, c] * g_x + w2c[1, c] * g_y + w2c[2, c] * g_z
            op = 1.0 / (1.0 + math.exp(-opacity_logits[i]))
            g_logits[i] = g[k, 6] * op * (1.0 - op)


# Columns of a frozen geometry row (:func:`frozen_geometry`): what the projection computes from the centre, the
# rotation and the pose alone. The EWA covariance is then (a r diag(s)) (a r diag(s))^T, a = J W (2 x 3).
_G_U, _G_V, _G_Z, _G_FRONT, _G_AR, _G_A, _G_R = 0, 1, 2, 3, 4, 10, 16
_G_COLS = 25


@numba.njit(parallel=True, cache=True, nogil=True)
def _frozen_geometry_kernel(means, quats, w2c, fx, fy, cx, cy, near, lim_x, lim_y, geo):
    """Per Gaussian: u, v, z, in front of the near plane (1.0 / 0.0), (a r) (2 x 3, the forward's t without the
    scales), a (2 x 3) and r (3 x 3), each by the same operations as :func:`_project_kernel` and
    :func:`_project_backward_kernel`, so the projections built on them are theirs to the bit."""
    for i in numba.prange(means.shape[0]):
        x, y, z = _to_camera(w2c, means, i)
        geo[i, _G_FRONT] = 1.0 if z > near else 0.0
        if not z > near:
            continue
        inv_z, j00, j02, j11, j12 = _ewa_jacobian(x, y, z, fx, fy, lim_x, lim_y)
        geo[i, _G_U] = fx * x * inv_z + cx
        geo[i, _G_V] = fy * y * inv_z + cy
        geo[i, _G_Z] = z
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(quats, i)
        a00 = j00 * w2c[0, 0] + j02 * w2c[2, 0]
        a01 = j00 * w2c[0, 1] + j02 * w2c[2, 1]
        a02 = j00 * w2c[0, 2] + j02 * w2c[2, 2]
        a10 = j11 * w2c[1, 0] + j12 * w2c[2, 0]
        a11 = j11 * w2c[1, 1] + j12 * w2c[2, 1]
        a12 = j11 * w2c[1, 2] + j12 * w2c[2, 2]
        geo[i, _G_AR + 0] = a00 * r00 + a01 * r10 + a02 * r20
        geo[i, _G_AR + 1] = a00 * r01 + a01 * r11 + a02 * r21
        geo[i, _G_AR + 2] = a00 * r02 + a01 * r12 + a02 * r22
        geo[i, _G_AR + 3] = a10 * r00 + a11 * r10 + a12 * r20
        geo[i, _G_AR + 4] = a10 * r01 + a11 * r11 + a12 * r21
        geo[i, _G_AR + 5] = a10 * r02 + a11 * r12 + a12 * r22
        # the backward kernel's a: J's clamped entries as it computes them
        clx = min(max(x * inv_z, -lim_x), lim_x)
        cly = min(max(y * inv_z, -lim_y), lim_y)
        b02 = -fx * clx * inv_z
        b12 = -fy * cly * inv_z
        for c in range(3):
            geo[i, _G_A + c] = j00 * w2c[0, c] + b02 * w2c[2, c]
            geo[i, _G_A + 3 + c] = j11 * w2c[1, c] + b12 * w2c[2, c]
        # the backward kernel's r: the same expressions of the same normalised quaternion
        for c, r in enumerate((r00, r01, r02, r10, r11, r12, r20, r21, r22)):
            geo[i, _G_R + c] = r


@numba.njit(parallel=True, cache=True, nogil=True)
def _frozen_project_kernel(geo, log_scales, opacity_logits, width, height, out):
    """:func:`_project_kernel` with the centres, rotations and pose of ``geo`` fixed: the same rows."""
    for i in numba.prange(geo.shape[0]):
        out[i, 8] = 0.0
        if geo[i, _G_FRONT] == 0.0:
            continue
        s0 = math.exp(log_scales[i, 0])
        s1 = math.exp(log_scales[i, 1])
        s2 = math.exp(log_scales[i, 2])
        t00 = geo[i, _G_AR + 0] * s0
        t01 = geo[i, _G_AR + 1] * s1
        t02 = geo[i, _G_AR + 2] * s2
        t10 = geo[i, _G_AR + 3] * s0
        t11 = geo[i, _G_AR + 4] * s1
        t12 = geo[i, _G_AR + 5] * s2
        _write_splat(out, i, geo[i, _G_U], geo[i, _G_V], geo[i, _G_Z], t00, t01, t02, t10, t11, t12,
                     opacity_logits[i], width, height)


@numba.njit(parallel=True, cache=True, nogil=True)
def _frozen_backward_kernel(geo, log_scales, opacity_logits, index, g, g_log_scales, g_logits):
    """The scale and opacity part of :func:`_project_backward_kernel` (centres, rotations and pose fixed), by the
    same operations: the same gradients to the bit."""
    n = index.shape[0]
    for chunk in numba.prange((n + _CHUNK - 1) // _CHUNK):
        sc = np.empty(3)
        a = np.empty((2, 3))
        m = np.empty((3, 3))
        t = np.empty((2, 3))
        g_t = np.empty((2, 3))
        g_m = np.empty((3, 3))
        for k in range(chunk * _CHUNK, min(n, (chunk + 1) * _CHUNK)):
            i = index[k]
            for b in range(3):
                sc[b] = math.exp(log_scales[i, b])
            for c in range(3):
                a[0, c] = geo[i, _G_A + c]
                a[1, c] = geo[i, _G_A + 3 + c]
            for r in range(3):
                for b in range(3):
                    m[r, b] = geo[i, _G_R + 3 * r + b] * sc[b]
            _covariance_backward(a, m, g[k, 2], g[k, 3], g[k, 4], t, g_t, g_m)
            for b in range(3):
                g_s = 0.0
                for r in range(3):
                    g_s += g_m[r, b] * geo[i, _G_R + 3 * r + b]
                g_log_scales[i, b] = g_s * sc[b]
            op = 1.0 / (1.0 + math.exp(-opacity_logits[i]))
            g_logits[i] = g[k, 6] * op * (1.0 - op)


def frozen_geometry(means: np.ndarray, quats: np.ndarray, w2c: np.ndarray, camera: Intrinsics,
                    near: float = 0.01) -> np.ndarray:
    """What :func:`project_arrays` computes from the centres, rotations and pose alone, once, for a fit that
    moves only scales and opacities (the local model's): (N, 25) rows for :func:`project_frozen` and
    :func:`project_frozen_backward`, which then give :func:`project_arrays` and the scale and opacity gradients of
    :func:`project_backward_arrays` to the bit, at a fraction of the work."""
    lim_x, lim_y = _frustum_limits(camera)
    geo = np.zeros((means.shape[0], _G_COLS))
    _frozen_geometry_kernel(means, quats, w2c, float(camera.fx), float(camera.fy), float(camera.cx),
                            float(camera.cy), near, lim_x, lim_y, geo)
    restore_torch_threads()
    return geo


def project_frozen(geo: np.ndarray, log_scales: np.ndarray, opacity_logits: np.ndarray,
                   camera: Intrinsics) -> np.ndarray:
    """:func:`project_arrays` over frozen geometry (:func:`frozen_geometry`): the same (N, 9) rows."""
    out = np.empty((geo.shape[0], 9))
    _frozen_project_kernel(geo, log_scales, opacity_logits, camera.width, camera.height, out)
    restore_torch_threads()
    return out


def project_frozen_backward(geo: np.ndarray, log_scales: np.ndarray, opacity_logits: np.ndarray, index: np.ndarray,
                            g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dL/d(log_scales, opacity_logits) as :func:`project_backward_arrays` gives them, over frozen geometry."""
    g_scales, g_logits = np.zeros_like(log_scales), np.zeros_like(opacity_logits)
    _frozen_backward_kernel(geo, log_scales, opacity_logits, index, g, g_scales, g_logits)
    restore_torch_threads()
    return g_scales, g_logits


def _f64(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float64).cpu().numpy())


def _frustum_limits(camera: Intrinsics) -> tuple[float, float]:
    return FRUSTUM_SLACK * (0.5 * camera.width / camera.fx), FRUSTUM_SLACK * (0.5 * camera.height / camera.fy)


def project_arrays(means: np.ndarray, quats: np.ndarray, log_scales: np.ndarray, opacity_logits: np.ndarray,
                   w2c: np.ndarray, camera: Intrinsics, near: float = 0.01) -> np.ndarray:
    """The projection on float64 numpy arrays: (N, 9) rows of u, v, conic a, b, c, z, radius, opacity and keep
    (1.0 where the Gaussian can touch the image)."""
    lim_x, lim_y = _frustum_limits(camera)
    out = np.empty((means.shape[0], 9))
    _project_kernel(means, quats, log_scales, opacity_logits, w2c, float(camera.fx), float(camera.fy),
                    float(camera.cx), float(camera.cy), camera.width, camera.height, near, lim_x, lim_y, out)
    restore_torch_threads()
    return out


def project_backward_arrays(means: np.ndarray, quats: np.ndarray, log_scales: np.ndarray,
                            opacity_logits: np.ndarray, w2c: np.ndarray, camera: Intrinsics, index: np.ndarray,
                            g: np.ndarray) -> list[np.ndarray]:
    """The chain rule of :func:`project_arrays` for the kept Gaussians ``index``: ``g`` (M, 7) holds dL/d(u, v,
    conic a, b, c, z, opacity); returns dL/d(means, quats, log_scales, opacity_logits) (zero where not kept)."""
    lim_x, lim_y = _frustum_limits(camera)
    grads = [np.zeros_like(a) for a in (means, quats, log_scales, opacity_logits)]
    _project_backward_kernel(means, quats, log_scales, opacity_logits, w2c, float(camera.fx), float(camera.fy),
                             lim_x, lim_y, index, g, *grads)
    restore_torch_threads()
    return grads


class _ProjectCPU(torch.autograd.Function):
    """Compiled projection with a hand-written backward to the Gaussians (not to the pose)."""

    @staticmethod
    def forward(ctx, means, quats, log_scales, opacity_logits, w2c, camera, near):
        arrays = [_f64(means), _f64(quats), _f64(log_scales), _f64(opacity_logits)]
        w2c_np = _f64(w2c)
        out = project_arrays(*arrays, w2c_np, camera, near)
        index = np.flatnonzero(out[:, 8] > 0.5)
        dtypes = [t.dtype for t in (means, quats, log_scales, opacity_logits)]
        ctx.saved = (arrays, w2c_np, camera, index, dtypes)
        index_t = torch.from_numpy(index)
        ctx.mark_non_differentiable(index_t)
        return index_t, torch.from_numpy(out if len(index) == len(out) else out[index])  # no copy when all are kept

    @staticmethod
    def backward(ctx, _g_index, g_sel):
        arrays, w2c_np, camera, index, dtypes = ctx.saved
        g = np.take(g_sel.to(torch.float64).cpu().numpy(), _PROJECTED_GRADS, axis=1)  # take: no fancy indexing
        grads = project_backward_arrays(*arrays, w2c_np, camera, index, g)
        return (*(torch.from_numpy(gr).to(dt) for gr, dt in zip(grads, dtypes)), None, None, None)


def project_cpu(cloud: GaussianCloud, camera: Intrinsics, world_to_camera: Tensor, near: float = 0.01) -> Splats:
    """:func:`~rrto_slam.render.projection.project` compiled: float64 splats of the Gaussians that can touch the image
    (same selection rules), differentiable w.r.t. the cloud but not the pose (pose gradients take the PyTorch
    projection). Spherical-harmonic colours are evaluated for the kept Gaussians only, with view directions taken
    as constants (a render that trains means with SH colours takes the PyTorch projection)."""
    index, sel = _ProjectCPU.apply(cloud.means, cloud.quats, cloud.log_scales, cloud.opacity_logits,
                                   world_to_camera.detach(), camera, near)
    colors = (cloud.colors if len(index) == len(cloud.colors) else cloud.colors[index]).to(torch.float64)
    if cloud.sh_rest is not None:
        w2c = world_to_camera.detach().to(torch.float64)
        dirs = cloud.means.detach()[index].to(torch.float64) + w2c[:3, :3].T @ w2c[:3, 3]
        dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True).clamp_min(1e-12)
        colors = sh_colors(colors, cloud.sh_rest[index].to(torch.float64), dirs)
    return Splats(index=index, means2d=sel[:, 0:2], conics=sel[:, 2:5], depths=sel[:, 5],
                  radii=sel[:, 6].detach().to(torch.int64), opacities=sel[:, 7], colors=colors)


@numba.njit(parallel=True, cache=True, nogil=True)
def _pose_tangent_kernel(means, index, w2c, fx, fy, out):
    """``out`` (M, 12): d u / d xi_j (j < 6) then d v / d xi_j for a left perturbation xi = [omega, v] of the pose,
    at the centres of the Gaussians ``index``: d p / d omega_i = e_i x p, d p / d v_i = e_i."""
    for k in numba.prange(index.shape[0]):
        i = index[k]
        x, y, z = _to_camera(w2c, means, i)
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
    restore_torch_threads()
    return out
