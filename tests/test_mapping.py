import numpy as np
import torch

from rrto_slam.config import MappingConfig
from rrto_slam.data import open_source
from rrto_slam.losses import psnr
from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.render import render


def _frames(synth, n):
    src = open_source(synth, max_frames=n)
    out = []
    for f in src:
        out.append((torch.from_numpy(f.rgb), torch.from_numpy(f.depth),
                    torch.from_numpy(np.linalg.inv(f.pose_c2w)).float()))
    return src.intrinsics, out


def test_first_frame_lifts_every_valid_pixel_and_later_frames_only_new_ones(synth_smooth):
    cam, frames = _frames(synth_smooth, 12)
    gmap = GlobalMap(cam, MappingConfig(replay_iters=0))
    n0 = gmap.add_frame(*frames[0])
    assert n0 == cam.width * cam.height and len(gmap) == n0
    n1 = gmap.add_frame(*frames[11])  # some 30 cm on: new surfaces at the borders
    assert 0 < n1 < 0.5 * n0  # most of it is already explained by frame 0's Gaussians
    assert len(gmap) == n0 + n1


def test_replay_training_improves_the_map_with_poses_frozen(synth_smooth):
    cam, frames = _frames(synth_smooth, 3)
    gmap = GlobalMap(cam, MappingConfig(replay_iters=0, densify_every=0))
    for fr in frames:
        gmap.add_frame(*fr)
    rgb, _, w2c = frames[1]
    with torch.no_grad():
        before = psnr(render(gmap.cloud, cam, w2c).rgb, rgb)
    gmap.replay(40)
    with torch.no_grad():
        after = psnr(render(gmap.cloud, cam, w2c).rgb, rgb)
    assert after > before + 1.0
    assert all(torch.equal(f[2], g[1]) for f, g in zip(frames, gmap.frames))  # poses untouched


def test_replay_sampling_prefers_recent_frames(synth_smooth):
    cam, frames = _frames(synth_smooth, 1)
    gmap = GlobalMap(cam, MappingConfig(), seed=0)
    gmap.frames = [frames[0][:1] * 2] * 10
    draws = np.array([gmap._sample_frame() for _ in range(2000)])
    assert abs((draws >= 5).mean() - 0.7) < 0.05


def test_densify_and_prune_keep_the_optimiser_consistent(synth_smooth):
    cam, frames = _frames(synth_smooth, 2)
    cfg = MappingConfig(replay_iters=0, densify_every=5, densify_grad=0.0, prune_opacity=0.5)
    gmap = GlobalMap(cam, cfg)
    for fr in frames:
        gmap.add_frame(*fr)
    with torch.no_grad():
        gmap.cloud.opacity_logits[:100] = -5.0  # faint: pruned
    n_before = len(gmap)
    gmap.replay(5)
    assert len(gmap) != n_before
    for group in gmap.opt.param_groups:
        p = group["params"][0]
        assert p.shape[0] == len(gmap)
        st = gmap.opt.state.get(p)
        if st:
            assert st["exp_avg"].shape == p.shape
    gmap.replay(2)  # still trains after the change of size


def test_local_gaussians_moved_to_the_world_render_the_same_image():
    from rrto_slam.camera import Intrinsics
    from rrto_slam.geometry import invert, se3_exp
    from rrto_slam.mapping.global_map import to_world
    from rrto_slam.render import GaussianCloud, render

    gen = torch.Generator().manual_seed(2)
    n = 300
    cam = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    means = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
    cloud = GaussianCloud(means, torch.randn(n, 4, generator=gen), torch.randn(n, 3, generator=gen) * 0.3 - 3,
                          torch.randn(n, generator=gen), torch.rand(n, 3, generator=gen))
    w2c = se3_exp(torch.tensor([0.3, -0.2, 0.5, 0.4, -0.1, 0.2]))
    a = render(cloud, cam, torch.eye(4))
    b = render(to_world(cloud, invert(w2c)), cam, w2c)
    assert torch.allclose(a.rgb, b.rgb, atol=1e-4) and torch.allclose(a.depth, b.depth, atol=1e-4)
