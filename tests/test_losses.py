import pytest
import torch

from rrto_slam.losses import photometric_loss, psnr, ssim, ssim_map_torch
from rrto_slam.losses_cpu import ssim_map_cpu


def test_ssim_identity_and_degradation():
    img = torch.rand(40, 50, 3, generator=torch.Generator().manual_seed(0))
    assert abs(float(ssim(img, img)) - 1.0) < 1e-6
    noisy = (img + 0.1 * torch.randn(40, 50, 3, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    assert float(ssim(img, noisy)) < 0.95
    assert float(ssim(img, noisy)) > float(ssim(img, torch.zeros_like(img)))


def test_photometric_loss_mixes_l1_and_ssim():
    a = torch.rand(20, 20, 3, generator=torch.Generator().manual_seed(2))
    b = torch.rand(20, 20, 3, generator=torch.Generator().manual_seed(3))
    l1 = (a - b).abs().mean()
    assert torch.isclose(photometric_loss(a, b, 0.0), l1)
    assert torch.isclose(photometric_loss(a, b, 0.2), 0.8 * l1 + 0.2 * (1 - ssim(a, b)), atol=1e-6)
    mask = torch.zeros(20, 20, dtype=torch.bool)
    assert float(photometric_loss(a, b, 0.0, mask)) == 0.0


def test_psnr():
    a = torch.zeros(4, 4, 3)
    assert abs(psnr(a, a + 0.1) - 20.0) < 1e-4


@pytest.mark.parametrize("size, dtype", [((7, 9), torch.float64), ((48, 64), torch.float64), ((30, 41), torch.float32)])
def test_compiled_ssim_matches_the_pytorch_reference(size, dtype):
    """The compiled map and its hand-written backward against the convolutions and autograd (images smaller than
    the window included: every tap then reaches the zero padding)."""
    gen = torch.Generator().manual_seed(size[0])
    a = torch.rand(*size, 3, generator=gen, dtype=dtype, requires_grad=True)
    b = torch.rand(*size, 3, generator=gen, dtype=dtype)
    weights = torch.rand(*size, generator=gen, dtype=dtype)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    grads = []
    for fn in (ssim_map_torch, ssim_map_cpu):
        out = fn(a, b)
        (out * weights).sum().backward()
        grads.append((out.detach(), a.grad.clone()))
        a.grad = None
    (ref, g_ref), (got, g_got) = grads
    assert got.dtype == dtype and g_got.dtype == dtype
    assert (ref - got).abs().max() <= tol
    assert (g_ref - g_got).norm() <= tol * g_ref.norm()


def test_ssim_takes_the_compiled_map_on_the_cpu(monkeypatch):
    """ssim_map dispatches: compiled on the CPU, the reference with the compiled kernels off or a gradient wanted
    for the second image."""
    import rrto_slam.losses as losses

    calls = []
    monkeypatch.setattr(losses, "ssim_map_cpu", lambda *args: calls.append(1) or ssim_map_torch(*args))
    a, b = torch.rand(20, 20, 3), torch.rand(20, 20, 3)
    ssim(a, b)
    assert calls == [1]
    ssim(a, b.requires_grad_(True))
    ssim(a, b.detach(), compiled=False)
    assert calls == [1]
