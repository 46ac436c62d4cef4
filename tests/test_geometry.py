import math

import gtsam
import numpy as np
import pytest
import torch

from rrto_slam import geometry as g


def _random_twists(n, rng):
    xi = rng.normal(size=(n, 6)) * [1, 1, 1, 2, 2, 2]
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    xi[:, :3] = axis * rng.uniform(0, math.pi * 0.999, size=(n, 1))
    return xi


def test_se3_exp_and_log_equal_gtsam_on_random_samples():
    rng = np.random.default_rng(1)
    xi = _random_twists(300, rng)
    ours = g.se3_exp(torch.from_numpy(xi)).numpy()
    for k in range(len(xi)):
        ref = gtsam.Pose3.Expmap(xi[k]).matrix()
        assert np.abs(ours[k] - ref).max() <= 1e-9
        log_ref = gtsam.Pose3.Logmap(gtsam.Pose3(ref))
        assert np.abs(g.se3_log(torch.from_numpy(ref)).numpy() - log_ref).max() <= 1e-9


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-5, 0.5, math.pi - 1e-2, math.pi - 1e-4, math.pi - 1e-6])
def test_se3_edge_angles_match_gtsam(angle):
    rng = np.random.default_rng(2)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    xi = np.r_[axis * angle, 0.3, -1.2, 2.0]
    ref = gtsam.Pose3.Expmap(xi).matrix()
    assert np.abs(g.se3_exp(torch.from_numpy(xi)).numpy() - ref).max() <= 1e-9
    ours_log = g.se3_log(torch.from_numpy(ref)).numpy()
    assert np.abs(ours_log - gtsam.Pose3.Logmap(gtsam.Pose3(ref))).max() <= 1e-9
    assert np.abs(ours_log - xi).max() <= 1e-9  # and the true tangent vector


def test_log_near_pi_recovers_axis_sign():
    axis = torch.tensor([0.6, -0.8, 0.0], dtype=torch.float64)
    for theta in (math.pi - 1e-7, math.pi - 1e-3):
        omega = g.so3_log(g.so3_exp(axis * theta))
        assert torch.allclose(omega, axis * theta, atol=1e-9)


def test_float32_exp_log_round_trip():
    xi = torch.from_numpy(_random_twists(100, np.random.default_rng(3))).float()
    back = g.se3_log(g.se3_exp(xi))
    assert back.dtype == torch.float32
    assert torch.allclose(back, xi, atol=5e-4)


def test_exp_has_finite_gradient_at_zero():
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    g.se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()
    # d exp / d xi at 0 is the generator: compare with central differences
    ref = torch.autograd.functional.jacobian(lambda x: g.se3_exp(x), torch.zeros(6, dtype=torch.float64))
    eps = 1e-6
    for i in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[i] = eps
        fd = (g.se3_exp(d) - g.se3_exp(-d)) / (2 * eps)
        assert torch.allclose(ref[..., i], fd, atol=1e-8)


def test_log_has_finite_gradient_at_identity():
    pose = torch.eye(4, dtype=torch.float64, requires_grad=True)
    g.se3_log(pose).sum().backward()
    assert torch.isfinite(pose.grad).all()


def test_invert_compose_relative():
    poses = g.se3_exp(torch.from_numpy(_random_twists(10, np.random.default_rng(4))))
    eye = torch.eye(4, dtype=torch.float64)
    assert torch.allclose(g.compose(poses, g.invert(poses)), eye.expand(10, 4, 4), atol=1e-12)
    d = g.relative(poses[0], poses[1])
    assert torch.allclose(d @ poses[0], poses[1], atol=1e-12)


def test_quaternion_round_trip_and_tum_order():
    rots = g.so3_exp(torch.from_numpy(_random_twists(200, np.random.default_rng(5))[:, :3]))
    q = g.rotmat_to_quat(rots)
    assert (q[:, 3] >= 0).all()
    assert torch.allclose(torch.linalg.norm(q, dim=1), torch.ones(200, dtype=torch.float64))
    assert torch.allclose(g.quat_to_rotmat(q), rots, atol=1e-12)
    # 90 degrees about z: TUM order (qx, qy, qz, qw)
    rz = g.so3_exp(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    expected = torch.tensor([0, 0, math.sqrt(0.5), math.sqrt(0.5)], dtype=torch.float64)
    assert torch.allclose(g.rotmat_to_quat(rz), expected)
    # against gtsam's quaternion (w, x, y, z)
    r = rots[7].numpy()
    gq = gtsam.Rot3(r).toQuaternion()
    ref = np.array([gq.x(), gq.y(), gq.z(), gq.w()]) * np.sign(gq.w())
    assert np.allclose(q[7].numpy(), ref, atol=1e-12)


def test_quaternion_near_pi_rotation():
    r = g.so3_exp(torch.tensor([math.pi - 1e-9, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(g.quat_to_rotmat(g.rotmat_to_quat(r)), r, atol=1e-12)


def test_orthonormalize_projects_to_so3():
    rng = np.random.default_rng(6)
    rots = g.so3_exp(torch.from_numpy(rng.normal(size=(20, 3))))
    noisy = rots + 1e-4 * torch.from_numpy(rng.normal(size=(20, 3, 3)))
    fixed = g.orthonormalize(noisy)
    assert (g.orthonormality_error(fixed) < 1e-12).all()
    assert torch.allclose(torch.det(fixed), torch.ones(20, dtype=torch.float64))
    assert (fixed - rots).abs().max() < 1e-3


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(7)
    src = rng.normal(size=(50, 3))
    rot = g.so3_exp(torch.from_numpy(rng.normal(size=3))).numpy()
    s_true, t_true = 2.5, np.array([1.0, -2.0, 0.5])
    dst = s_true * src @ rot.T + t_true
    s, r, t = g.umeyama(src, dst)
    assert abs(s - s_true) < 1e-10 and np.allclose(r, rot, atol=1e-10) and np.allclose(t, t_true, atol=1e-10)
    s1, r1, _ = g.umeyama(src, dst, with_scale=False)
    assert s1 == 1.0 and np.allclose(r1, rot, atol=1e-8)


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(ValueError):
        g.umeyama(np.zeros((5, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError):
        g.umeyama(np.zeros((5, 3)), np.ones((4, 3)))
