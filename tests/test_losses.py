import torch

from rrto_slam.losses import photometric_loss, psnr, ssim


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
