"""Property-based tests (hypothesis): geometry round trips, Umeyama, file round trips, cycle confidence."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rrto_slam.backend.reliability import cycle_confidence
from rrto_slam.camera import Intrinsics
from rrto_slam.file_interface import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    read_colmap_model,
    read_tum_trajectory,
    write_colmap_model,
    write_tum_trajectory,
)
from rrto_slam.geometry import se3_exp, se3_log, so3_exp, umeyama

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
rotvec = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)).filter(lambda w: np.linalg.norm(w) < np.pi - 1e-3)
tangent = st.tuples(rotvec, arrays(np.float64, 3, elements=st.floats(-5.0, 5.0))).map(lambda p: np.r_[p[0], p[1]])


@settings(max_examples=200, deadline=None)
@given(tangent)
def test_se3_log_inverts_exp(xi):
    back = se3_log(se3_exp(torch.from_numpy(xi))).numpy()
    assert np.allclose(back, xi, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(tangent, st.floats(0.1, 10.0), arrays(np.float64, (12, 3), elements=finite), st.integers(0, 10_000))
def test_umeyama_recovers_a_random_similarity(xi, scale, pts, seed):
    pts = pts + np.random.default_rng(seed).normal(0, 1, pts.shape)  # never degenerate
    pose = se3_exp(torch.from_numpy(xi)).numpy()
    dst = scale * pts @ pose[:3, :3].T + pose[:3, 3]
    s, r, t = umeyama(pts, dst, with_scale=True)
    assert np.isclose(s, scale, rtol=1e-8) and np.allclose(r, pose[:3, :3], atol=1e-8)
    assert np.allclose(t, pose[:3, 3], atol=1e-7 * max(1.0, scale))


@settings(max_examples=50, deadline=None)
@given(st.lists(tangent, min_size=1, max_size=8), st.floats(0.0, 2e9))
def test_tum_round_trip(tmp_path_factory, xis, t0):
    poses = np.stack([se3_exp(torch.from_numpy(x)).numpy() for x in xis])
    ts = t0 + np.arange(len(xis)) * 0.033
    path = tmp_path_factory.mktemp("tum") / "t.txt"
    write_tum_trajectory(path, ts, poses)
    ts2, poses2 = read_tum_trajectory(path)
    assert np.allclose(ts2, ts, atol=1e-6 * max(1.0, t0 * 1e-9)) and np.allclose(poses2, poses, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.lists(tangent, min_size=1, max_size=5), st.floats(50, 2000), st.floats(-100, 100))
def test_colmap_text_round_trip(tmp_path_factory, xis, focal, offset):
    intr = Intrinsics(focal, focal * 1.01, 319.5 + offset, 239.5 - offset, 640, 480)
    images = [ColmapImage(i + 1, f"frame_{i:04d}.png", 1, se3_exp(torch.from_numpy(x)).numpy())
              for i, x in enumerate(xis)]
    model = ColmapModel({1: ColmapCamera.pinhole(1, intr)}, images)
    d = tmp_path_factory.mktemp("colmap")
    write_colmap_model(d, model)
    back = read_colmap_model(d)
    cam = back.cameras[1].intrinsics()
    assert np.allclose([cam.fx, cam.fy, cam.cx, cam.cy], [intr.fx, intr.fy, intr.cx, intr.cy], rtol=1e-9)
    assert [im.name for im in back.images] == [im.name for im in images]
    for a, b in zip(back.images, images):
        assert np.allclose(a.world_to_camera, b.world_to_camera, atol=1e-9)


def _pose(w=(0, 0, 0), v=(0, 0, 0)):
    return se3_exp(torch.tensor([*w, *v], dtype=torch.float64)).numpy()


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, 3, elements=st.floats(-0.1, 0.1)), arrays(np.float64, 3, elements=st.floats(-0.2, 0.2)),
       tangent, st.floats(1.0, 3.0))
def test_cycle_confidence_bounded_and_monotone_in_each_residual(e_t, e_w, fwd_xi, grow):
    fwd = se3_exp(torch.from_numpy(fwd_xi * 0.1)).numpy()
    inv = np.linalg.inv(fwd)

    def conf(t_scale, r_scale):  # backward = (residual) * inverse: the cycle is exactly the residual
        res = np.eye(4)
        res[:3, :3] = so3_exp(torch.from_numpy(e_w * r_scale)).numpy()
        res[:3, 3] = e_t * t_scale
        return cycle_confidence(fwd, res @ inv).c

    base = conf(1.0, 1.0)
    assert 0.0 < base <= 1.0
    assert conf(grow, 1.0) <= base + 1e-12  # a larger translational residual never raises c
    if np.linalg.norm(e_w) * grow < np.pi:
        assert conf(1.0, grow) <= base + 1e-12  # ... nor a larger rotational one (below pi)
    assert abs(conf(0.0, 0.0) - 1.0) < 1e-12  # (numerical inverse: not bit-exact)
