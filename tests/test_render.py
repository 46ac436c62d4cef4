"""The rasteriser: the compiled CPU backend against the PyTorch reference, gradients against finite
differences, and a fit of a real frame."""

import numpy as np
import pytest
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.geometry import se3_exp
from rrto_slam.render import GaussianCloud, render, resolve_backend
from rrto_slam.render.composite import bin_splats
from rrto_slam.render.gaussians import lift_rgbd

CAM = Intrinsics(60, 60, 31.5, 23.5, 64, 48)


def random_cloud(n, seed, dtype=torch.float32, sh=False):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen, dtype=dtype)  # noqa: E731
    means = r(n, 3) * torch.tensor([1.0, 0.8, 0.5], dtype=dtype) + torch.tensor([0, 0, 4.0], dtype=dtype)
    log_scales = torch.log(torch.rand(n, 3, generator=gen, dtype=dtype) * 0.25 + 0.04)
    return GaussianCloud(means, r(n, 4), log_scales, r(n), torch.rand(n, 3, generator=gen, dtype=dtype),
                         0.2 * r(n, 15, 3) if sh else None)


def grads_of(cloud, pose_xi, backend, weights):
    tensors = cloud.tensors()
    for t in list(tensors.values()) + [pose_xi]:
        t.requires_grad_(True)
        t.grad = None
    out = render(cloud, CAM, se3_exp(pose_xi), backend=backend, background=torch.tensor([0.1, 0.2, 0.3]))
    loss = (out.rgb * weights[0]).sum() + (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
    loss.backward()
    return out, {**{k: v.grad.clone() for k, v in tensors.items()}, "pose": pose_xi.grad.clone()}


@pytest.mark.parametrize("seed, sh", [(0, False), (1, False), (2, True)])
def test_cpu_backend_matches_torch_reference(seed, sh):
    cloud = random_cloud(400, seed, sh=sh)
    gen = torch.Generator().manual_seed(seed + 100)
    weights = (torch.rand(48, 64, 3, generator=gen), torch.rand(48, 64, generator=gen),
               torch.rand(48, 64, generator=gen))
    xi = torch.tensor([0.02, -0.01, 0.03, 0.05, -0.02, 0.1])
    ref, g_ref = grads_of(cloud, xi.clone(), "torch", weights)
    out, g_cpu = grads_of(cloud, xi.clone(), "cpu", weights)
    assert ref.alpha.max() > 0.5  # the scene covers the image
    for a, b in ((ref.rgb, out.rgb), (ref.depth, out.depth), (ref.alpha, out.alpha)):
        assert (a - b).abs().max() <= 1e-4
    for name, g in g_ref.items():
        rel = (g - g_cpu[name]).norm() / g.norm()
        assert g.norm() > 0 and rel <= 1e-3, name


def test_torch_reference_passes_gradcheck():
    cloud = random_cloud(6, 5, dtype=torch.float64)
    cloud.means[:, 2] = 3.0 + torch.arange(6, dtype=torch.float64) * 0.1
    cloud.log_scales.fill_(np.log(0.3))
    cam = Intrinsics(12, 12, 5.5, 4.5, 12, 10)
    names = list(cloud.tensors())

    def f(means, quats, log_scales, logits, colors, xi):
        c = GaussianCloud(means, quats, log_scales, logits, colors)
        o = render(c, cam, se3_exp(xi), backend="torch")
        return o.rgb, o.depth, o.alpha

    inputs = [cloud.tensors()[k].clone().requires_grad_(True) for k in names]
    inputs.append(torch.tensor([0.01, 0.02, -0.01, 0.03, 0.0, 0.02], dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_pose_gradient_matches_finite_differences(backend):
    # float64 and few, broad splats: the 1/255 cut-off ring of a splat crosses no pixel centre within +-eps,
    # so central differences see only the smooth part the analytic gradient describes.
    cloud = random_cloud(20, 7, dtype=torch.float64)
    cloud.log_scales.copy_(torch.log(0.3 + 0.3 * torch.rand(20, 3, dtype=torch.float64)))
    target = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    base = se3_exp(torch.tensor([0.01, 0.02, 0.0, 0.1, 0.0, 0.0], dtype=torch.float64))

    def loss(xi):
        out = render(cloud, CAM, se3_exp(xi) @ base, backend=backend)
        return ((out.rgb - target) ** 2).sum() + 0.1 * out.depth.sum()

    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    loss(xi).backward()
    eps = 1e-6
    fd = torch.zeros(6, dtype=torch.float64)
    for i in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[i] = eps
        with torch.no_grad():
            fd[i] = (loss(d) - loss(-d)) / (2 * eps)
    assert torch.allclose(xi.grad, fd, rtol=1e-4, atol=1e-4 * fd.abs().max()), (xi.grad, fd)


def test_empty_and_behind_camera_scenes_render_background():
    cloud = random_cloud(50, 1)
    cloud.means[:, 2] = -5.0  # all behind the camera
    bg = torch.tensor([0.2, 0.4, 0.6])
    for backend in ("torch", "cpu"):
        out = render(cloud, CAM, torch.eye(4), backend=backend, background=bg)
        assert torch.allclose(out.rgb, bg.expand(48, 64, 3)) and out.alpha.abs().max() == 0


def test_single_opaque_gaussian_depth_and_alpha():
    cloud = GaussianCloud(torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]),
                          torch.log(torch.full((1, 3), 0.5)), torch.tensor([10.0]), torch.tensor([[1.0, 0.5, 0.25]]))
    out = render(cloud, CAM, torch.eye(4), backend="cpu")
    centre = (24, 32)  # pixel centre nearest cx, cy = 31.5, 23.5
    alpha = float(out.alpha[centre])
    assert alpha == pytest.approx(0.99, abs=1e-3)  # opacity clamp
    assert float(out.depth[centre]) == pytest.approx(2.0 * alpha, rel=1e-5)  # accumulated, not normalised
    assert float(out.expected_depth()[centre]) == pytest.approx(2.0, rel=1e-5)
    assert torch.allclose(out.rgb[centre], torch.tensor([1.0, 0.5, 0.25]) * out.alpha[centre], atol=1e-5)


def test_tile_binning_orders_front_to_back():
    rng = np.random.default_rng(0)
    m = rng.uniform(0, 64, size=(200, 2))
    depths = rng.uniform(1, 5, size=200)
    bins = bin_splats(m, np.full(200, 3), depths, 64, 48, 8)
    for t in range(bins.tiles_x * bins.tiles_y):
        ids = bins.ids[bins.ranges[t]:bins.ranges[t + 1]]
        assert np.all(np.diff(depths[ids]) >= 0)
    # every splat appears in the tile holding its centre
    for g in range(200):
        tx, ty = min(int(m[g, 0] // 8), 7), min(int(m[g, 1] // 8), 5)
        t = ty * bins.tiles_x + tx
        assert g in bins.ids[bins.ranges[t]:bins.ranges[t + 1]]
    # and each tile holds exactly the splats whose square touches it, front to back, ties by index
    lo, hi = np.clip(np.floor((m - 3) / 8), 0, [7, 5]), np.clip(np.floor((m + 3) / 8), 0, [7, 5])
    order = np.argsort(depths.astype(np.float32), kind="stable")
    for t in range(bins.tiles_x * bins.tiles_y):
        tx, ty = t % bins.tiles_x, t // bins.tiles_x
        touch = [g for g in order if lo[g, 0] <= tx <= hi[g, 0] and lo[g, 1] <= ty <= hi[g, 1]]
        assert bins.ids[bins.ranges[t]:bins.ranges[t + 1]].tolist() == touch


def test_tile_size_does_not_change_the_image():
    cloud = random_cloud(300, 4)
    a = render(cloud, CAM, torch.eye(4), backend="cpu", tile_size=16).rgb
    b = render(cloud, CAM, torch.eye(4), backend="cpu", tile_size=4).rgb
    assert (a - b).abs().max() < 1e-6


def test_backend_resolution():
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"
    with pytest.raises(ValueError, match="unknown render backend"):
        resolve_backend("opengl", torch.device("cpu"))


def _psnr(a, b):
    return float(-10 * torch.log10(((a - b) ** 2).mean()))


def fit_frame(rgb, depth, cam, iters, backend="cpu"):
    """Positions frozen; colours, opacities, scales learn (DESIGN section 1, step 1)."""
    cloud = lift_rgbd(rgb, depth, cam)
    cloud.requires_grad_(True, names=("colors", "opacity_logits", "log_scales"))
    opt = torch.optim.Adam([{"params": [cloud.colors], "lr": 0.02}, {"params": [cloud.opacity_logits], "lr": 0.05},
                            {"params": [cloud.log_scales], "lr": 0.01}])
    means0 = cloud.means.clone()
    for _ in range(iters):
        opt.zero_grad()
        out = render(cloud, cam, torch.eye(4), backend=backend)
        (out.rgb - rgb).abs().mean().backward()
        opt.step()
    assert torch.equal(cloud.means, means0)
    with torch.no_grad():
        return _psnr(render(cloud, cam, torch.eye(4), backend=backend).rgb, rgb)


def test_lifted_real_frame_fits_to_30db(seven_scenes):
    from rrto_slam.data import open_source
    from rrto_slam.depth import fill_invalid

    src = open_source(seven_scenes, resolution=(160, 120))
    f = src[0]
    psnr = fit_frame(torch.from_numpy(f.rgb), torch.from_numpy(fill_invalid(f.depth)), src.intrinsics, 150)
    assert psnr >= 30.0


def test_lifted_synthetic_frame_fits(synth_smooth):
    from rrto_slam.data import open_source

    src = open_source(synth_smooth)
    f = src[0]
    psnr = fit_frame(torch.from_numpy(f.rgb), torch.from_numpy(f.depth), src.intrinsics, 100)
    assert psnr >= 30.0


def test_pose_jacobian_pass_matches_autograd_gradient():
    from rrto_slam.render import render_pose_jacobian

    cloud = random_cloud(300, 11)
    cloud.log_scales.copy_(torch.log(torch.full((300, 3), 0.05)))
    pose = se3_exp(torch.tensor([0.01, -0.02, 0.01, 0.05, 0.02, 0.1]))
    target = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(4))
    order = cloud.means @ pose[2, :3] + pose[2, 3]
    at, jac = render_pose_jacobian(cloud, CAM, pose, sort_depths=order)
    rgb = at.rgb
    ref = render(cloud, CAM, pose, backend="cpu", sort_depths=order)
    for a, b in ((at.rgb, ref.rgb), (at.depth, ref.depth), (at.alpha, ref.alpha)):
        assert (a.float() - b).abs().max() < 1e-6
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    out = render(cloud, CAM, (se3_exp(xi) @ pose.double()).float(), backend="cpu", sort_depths=order)
    (0.5 * ((out.rgb - target) ** 2).sum()).backward()
    g = torch.einsum("hwc,hwcj->j", rgb - target.double(), jac)
    # rotations and sideways motion move texture through the splat centres, which the pass carries exactly;
    # motion along the optical axis (v_z) also grows and shrinks splats, the documented left-out term
    lateral = [0, 1, 2, 3, 4]
    assert torch.allclose(g[lateral], xi.grad[lateral], rtol=0.05, atol=0.05 * xi.grad.abs().max()), (g, xi.grad)
    assert torch.sign(g[5]) == torch.sign(xi.grad[5])


def test_depth_order_is_a_stable_argsort():
    """The binning's radix sort orders float32 depths as numpy's stable sort does: negatives, ties (by index),
    signed zeros and infinities included."""
    from rrto_slam.render.composite import depth_order

    rng = np.random.default_rng(5)
    cases = [rng.random(20000), rng.standard_normal(3000) * 5, np.round(rng.random(4000) * 20),
             np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, 2.0, 2.0, 1.0, -0.0])]
    for depths in cases:
        x = depths.astype(np.float32)
        assert np.array_equal(depth_order(x), np.argsort(x, kind="stable"))
