"""SO(3) / SE(3) / Sim(3) maths on batched torch tensors.

Conventions (docs/design.md section 3):
- A pose is a 4x4 homogeneous matrix, shape (..., 4, 4). Which frame it maps from and to is the caller's
  business; the pipeline stores world-to-camera poses.
- Tangent vectors are ordered [omega, v] (rotation first), shape (..., 6), exactly as GTSAM's
  ``Pose3.Expmap`` / ``Pose3.Logmap``: ``exp([omega, v]) = [[R, J_l(omega) v], [0, 1]]``.
- Quaternions are in TUM order ``(qx, qy, qz, qw)``, unit norm, ``qw >= 0``.

Every function works in float32 and float64, on any device, and is differentiable. Small-angle and
near-pi cases use series or a dedicated branch; all branches are evaluated on safe inputs and selected with
``torch.where`` so gradients stay finite at exactly zero rotation (where pose optimisation starts).
"""

from __future__ import annotations

import math

import numpy as np
import torch

Tensor = torch.Tensor

_SMALL_ANGLE = 1e-4  # below this |omega| (rad) the Taylor series are exact to float64 round-off
_NEAR_PI = 1e-3  # within this of pi the rotation axis is read from the symmetric part of R


def hat(omega: Tensor) -> Tensor:
    """Skew-symmetric matrix of ``omega``, (..., 3) -> (..., 3, 3), so that ``hat(a) @ b == cross(a, b)``."""
    x, y, z = omega.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*omega.shape[:-1], 3, 3)


def vee(m: Tensor) -> Tensor:
    """Inverse of :func:`hat` for skew matrices, (..., 3, 3) -> (..., 3). Uses the antisymmetric part."""
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1
    )


def _exp_coefficients(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A = sin(t)/t, B = (1-cos t)/t^2, C = (t - sin t)/t^3, stable for t -> 0."""
    small = theta2 < _SMALL_ANGLE**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    a = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(t)) / t2)
    c = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040, (t - torch.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(omega: Tensor) -> Tensor:
    """Rodrigues' formula: rotation vector (..., 3) -> rotation matrix (..., 3, 3)."""
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _exp_coefficients(theta2)
    w = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(w)
    return eye + a[..., None, None] * w + b[..., None, None] * (w @ w)


def so3_left_jacobian(omega: Tensor) -> Tensor:
    """Left Jacobian J_l(omega) of SO(3), (..., 3) -> (..., 3, 3); the V matrix of the SE(3) exponential."""
    theta2 = (omega * omega).sum(-1)
    _, b, c = _exp_coefficients(theta2)
    w = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(w)
    return eye + b[..., None, None] * w + c[..., None, None] * (w @ w)


def so3_log(rot: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3) with angle in [0, pi]."""
    s = vee(rot)  # = sin(theta) * axis
    sin_t = torch.linalg.norm(s, dim=-1)
    cos_t = ((rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2]) - 1) / 2
    theta = torch.atan2(sin_t, cos_t)

    # Generic and small-angle branch: omega = theta / sin(theta) * s.
    small = theta < _SMALL_ANGLE
    sin_safe = torch.where(small, torch.ones_like(sin_t), sin_t)
    factor = torch.where(small, 1 + theta**2 / 6 + 7 * theta**4 / 360, theta / sin_safe)
    omega = factor[..., None] * s

    # Near pi: sin(theta) carries no precision; (R + R^T)/2 = cos(t) I + (1 - cos t) a a^T gives the axis.
    near_pi = (math.pi - theta) < _NEAR_PI
    if bool(near_pi.any()):
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        sym = 0.5 * (rot + rot.transpose(-1, -2)) - cos_t[..., None, None] * eye
        aat = sym / (1 - cos_t).clamp_min(1e-12)[..., None, None]
        diag = torch.diagonal(aat, dim1=-2, dim2=-1)
        col = diag.argmax(-1)
        axis = torch.take_along_dim(aat, col[..., None, None].expand(*col.shape, 3, 1), dim=-1)[..., 0]
        axis = axis / torch.linalg.norm(axis, dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.where((axis * s).sum(-1) < 0, -1.0, 1.0).to(rot.dtype)
        omega = torch.where(near_pi[..., None], (sign * theta)[..., None] * axis, omega)
    return omega


def so3_left_jacobian_inv(omega: Tensor) -> Tensor:
    """Inverse of :func:`so3_left_jacobian`, (..., 3) -> (..., 3, 3); valid for |omega| < 2 pi."""
    theta2 = (omega * omega).sum(-1)
    small = theta2 < _SMALL_ANGLE**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    d = torch.where(
        small,
        1 / 12 + theta2 / 720 + theta2**2 / 30240,
        (1 - t * torch.sin(t) / (2 * (1 - torch.cos(t)))) / t2,
    )
    w = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(w)
    return eye - 0.5 * w + d[..., None, None] * (w @ w)


def se3_exp(xi: Tensor) -> Tensor:
    """Tangent vector ``[omega, v]`` (..., 6) -> pose (..., 4, 4); equals ``gtsam.Pose3.Expmap``."""
    omega, v = xi[..., :3], xi[..., 3:]
    rot = so3_exp(omega)
    trans = (so3_left_jacobian(omega) @ v[..., None])[..., 0]
    return from_rt(rot, trans)


def se3_log(pose: Tensor) -> Tensor:
    """Pose (..., 4, 4) -> tangent vector ``[omega, v]`` (..., 6); equals ``gtsam.Pose3.Logmap``."""
    omega = so3_log(pose[..., :3, :3])
    v = (so3_left_jacobian_inv(omega) @ pose[..., :3, 3:4])[..., 0]
    return torch.cat([omega, v], dim=-1)


def from_rt(rot: Tensor, trans: Tensor) -> Tensor:
    """Stack rotation (..., 3, 3) and translation (..., 3) into a homogeneous pose (..., 4, 4)."""
    top = torch.cat([rot, trans[..., None]], dim=-1)
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def compose(a: Tensor, b: Tensor) -> Tensor:
    """Pose product ``a @ b``, (..., 4, 4) each."""
    return a @ b


def invert(pose: Tensor) -> Tensor:
    """Inverse of a rigid pose (..., 4, 4), using R^T rather than a general matrix inverse."""
    rt = pose[..., :3, :3].transpose(-1, -2)
    return from_rt(rt, -(rt @ pose[..., :3, 3:4])[..., 0])


def relative(pose_a: Tensor, pose_b: Tensor) -> Tensor:
    """``Delta_{a->b} = P_b P_a^{-1}`` for world-to-camera poses (docs/design.md notation)."""
    return pose_b @ invert(pose_a)


def rotmat_to_quat(rot: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) in TUM order (qx, qy, qz, qw), qw >= 0.

    Shepperd's method: the largest of the four candidate denominators is used, so it is exact near pi too.
    """
    m = rot
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    diag = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 + m11 - m00 - m22, 1 + m22 - m00 - m11], -1)
    cands = torch.stack(
        [  # row k is 4 q_k * (qx, qy, qz, qw) for k = w, x, y, z
            torch.stack([m21 - m12, m02 - m20, m10 - m01, diag[..., 0]], -1),
            torch.stack([diag[..., 1], m01 + m10, m02 + m20, m21 - m12], -1),
            torch.stack([m01 + m10, diag[..., 2], m12 + m21, m02 - m20], -1),
            torch.stack([m02 + m20, m12 + m21, diag[..., 3], m10 - m01], -1),
        ],
        dim=-2,
    )
    pick = diag.argmax(-1)
    q = torch.take_along_dim(cands, pick[..., None, None].expand(*pick.shape, 1, 4), dim=-2)[..., 0, :]
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_to_rotmat(quat: Tensor) -> Tensor:
    """Quaternion (..., 4) in TUM order (qx, qy, qz, qw) -> rotation matrix (..., 3, 3). Normalises first."""
    q = quat / torch.linalg.norm(quat, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def orthonormalize(rot: Tensor) -> Tensor:
    """Nearest rotation matrix (Frobenius norm) to ``rot`` (..., 3, 3), via SVD with a det(+1) fix."""
    u, _, vh = torch.linalg.svd(rot)
    d = torch.det(u @ vh)
    fix = torch.ones_like(rot[..., 0])
    fix[..., 2] = d.sign()
    return (u * fix[..., None, :]) @ vh


def orthonormality_error(rot: Tensor) -> Tensor:
    """max |R^T R - I| per matrix, (..., 3, 3) -> (...); 7-Scenes poses sit near 1e-4."""
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    return (rot.transpose(-1, -2) @ rot - eye).abs().amax(dim=(-1, -2))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), as evo aligns trajectories.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 (N >= 2 when only translation matters).
        with_scale: estimate ``s``; otherwise ``s = 1`` (SE(3) alignment).
    Returns:
        ``(s, R (3, 3), t (3,))`` as float64 numpy.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 2:
        raise ValueError("umeyama needs at least two point pairs")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    sigma2 = (xs**2).sum(1).mean()
    if with_scale and sigma2 <= 1e-300:
        raise ValueError("umeyama: degenerate point set (all source points coincide)")
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        fix[2, 2] = -1
    rot = u @ fix @ vt
    scale = float(np.trace(np.diag(d) @ fix) / sigma2) if with_scale else 1.0
    trans = mu_d - scale * rot @ mu_s
    return scale, rot, trans


def rotation_angle(rot: np.ndarray) -> np.ndarray:
    """Angle (radians) of rotation matrices (..., 3, 3), from the skew part and the trace (accurate near 0 and
    pi alike, unlike arccos of the trace alone)."""
    rot = np.asarray(rot, np.float64)
    skew = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                     rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin_t = 0.5 * np.linalg.norm(skew, axis=-1)
    cos_t = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.arctan2(sin_t, cos_t)
