import numpy as np
import pytest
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


class _Committed:
    """The caller's side of the map: the committed frames' (rgb, world_to_camera), as the tracker's records are."""

    def __init__(self, gmap):
        self.gmap, self.frames = gmap, []

    def add(self, rgb, depth, w2c):
        self.frames.append((rgb, w2c))
        return self.gmap.add_frame(self.frames, depth)


def test_first_frame_lifts_every_valid_pixel_and_later_frames_only_new_ones(synth_smooth):
    cam, frames = _frames(synth_smooth, 12)
    gmap = GlobalMap(cam, MappingConfig(replay_iters=0))
    committed = _Committed(gmap)
    n0 = committed.add(*frames[0])
    assert n0 == cam.width * cam.height and len(gmap) == n0
    n1 = committed.add(*frames[11])  # some 30 cm on: new surfaces at the borders
    assert 0 < n1 < 0.5 * n0  # most of it is already explained by frame 0's Gaussians
    assert len(gmap) == n0 + n1


def test_replay_training_improves_the_map_with_poses_frozen(synth_smooth):
    cam, frames = _frames(synth_smooth, 3)
    gmap = GlobalMap(cam, MappingConfig(replay_iters=0, densify_every=0))
    committed = _Committed(gmap)
    for fr in frames:
        committed.add(*fr)
    poses = [w2c.clone() for _, w2c in committed.frames]
    rgb, _, w2c = frames[1]
    with torch.no_grad():
        before = psnr(render(gmap.cloud, cam, w2c).rgb, rgb)
    gmap.replay(40, committed.frames)
    with torch.no_grad():
        after = psnr(render(gmap.cloud, cam, w2c).rgb, rgb)
    assert after > before + 1.0
    assert all(torch.equal(p, f[1]) for p, f in zip(poses, committed.frames))  # poses untouched (copies taken)


def test_replay_sampling_prefers_recent_frames(synth_smooth):
    cam, frames = _frames(synth_smooth, 1)
    gmap = GlobalMap(cam, MappingConfig(), seed=0)
    draws = np.array([gmap._sample_frame(10) for _ in range(2000)])
    assert abs((draws >= 5).mean() - 0.7) < 0.05


def test_densify_and_prune_keep_the_optimiser_consistent(synth_smooth):
    cam, frames = _frames(synth_smooth, 2)
    cfg = MappingConfig(replay_iters=0, densify_every=5, densify_grad=0.0, prune_opacity=0.5)
    gmap = GlobalMap(cam, cfg)
    committed = _Committed(gmap)
    for fr in frames:
        committed.add(*fr)
    with torch.no_grad():
        gmap.cloud.opacity_logits[:100] = -5.0  # faint: pruned
    n_before = len(gmap)
    gmap.replay(5, committed.frames)
    assert len(gmap) != n_before
    for group in gmap.opt.param_groups:
        p = group["params"][0]
        assert p.shape[0] == len(gmap)
        st = gmap.opt.state[p]  # every parameter has been stepped: its moments must follow the new size
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
    gmap.replay(2, committed.frames)  # still trains after the change of size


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


def test_each_gaussian_remembers_the_frame_that_inserted_it_through_densification(synth_smooth):
    cam, frames = _frames(synth_smooth, 12)
    cfg = MappingConfig(replay_iters=0, densify_every=3, densify_grad=0.0)
    gmap = GlobalMap(cam, cfg)
    committed = _Committed(gmap)
    n0 = committed.add(*frames[0])
    n1 = committed.add(*frames[11])
    assert gmap.born.tolist() == [0] * n0 + [1] * n1
    older = gmap.geometry_before(0)
    assert len(older) == n0 and torch.equal(older.means, gmap.cloud.means[:n0])
    gmap.replay(3, committed.frames)  # clones / splits inherit their source's frame
    assert len(gmap.born) == len(gmap) > n0 + n1
    assert set(gmap.born.tolist()) == {0, 1}
    assert len(gmap.geometry_before(1)) == len(gmap)


def _two_frames_and_a_move(synth_smooth):
    """A map of frames 0 and 11, frame 11's pose, which Gaussians it inserted, and a new pose for it."""
    from rrto_slam.geometry import se3_exp

    cam, frames = _frames(synth_smooth, 12)
    gmap = GlobalMap(cam, MappingConfig(replay_iters=0, densify_every=0))
    committed = _Committed(gmap)
    committed.add(*frames[0])
    committed.add(*frames[11])
    w2c = frames[11][2]
    moved = (se3_exp(torch.tensor([0.01, -0.02, 0.005, 0.03, 0.0, -0.02], dtype=torch.float64)) @ w2c.double()).float()
    return cam, gmap, w2c, gmap.born == 1, moved


def test_moving_a_frame_moves_its_own_gaussians_only(synth_smooth):
    cam, gmap, w2c, mine, moved = _two_frames_and_a_move(synth_smooth)
    with torch.no_grad():
        before = render(gmap.cloud.select(mine), cam, w2c).rgb
    others = gmap.cloud.means[~mine].detach().clone()
    gmap.move_frame(1, w2c, moved)
    assert torch.equal(gmap.cloud.means[~mine], others)
    with torch.no_grad():  # frame 1's Gaussians look the same from its new pose as they did from the old one
        after = render(gmap.cloud.select(mine), cam, moved).rgb
    assert float((after - before).abs().max()) < 1e-3


def test_moving_a_frame_with_a_depth_scale_keeps_its_view_and_scales_its_depth(synth_smooth):
    """Bundle adjustment's correction: the frame's Gaussians follow its new pose and their camera depth (and size)
    is multiplied by the frame's depth scale, so the frame still sees the same image."""
    cam, gmap, w2c, mine, moved = _two_frames_and_a_move(synth_smooth)
    with torch.no_grad():
        before = render(gmap.cloud.select(mine), cam, w2c)
    gmap.move_frame(1, w2c, moved, scale=1.25)
    with torch.no_grad():
        after = render(gmap.cloud.select(mine), cam, moved)
    assert float((after.rgb - before.rgb).abs().mean()) < 2e-3  # the same picture from the new pose
    covered = before.alpha > 0.9
    ratio = after.expected_depth()[covered] / before.expected_depth()[covered]
    assert float(ratio.median()) == pytest.approx(1.25, rel=1e-3)


@pytest.mark.parametrize("contiguous", [True, False])
def test_map_optimiser_takes_torch_adams_steps(contiguous):
    """MapAdam is ``torch.optim.Adam`` (no weight decay) on each tensor: the compiled pass on contiguous host tensors
    (float64 arithmetic on float32 values: a rounding apart), PyTorch's own operations elsewhere (to the bit)."""
    from rrto_slam.mapping.global_map import MapAdam

    gen = torch.Generator().manual_seed(0)
    start = torch.randn(500, 3, generator=gen)
    ours = start.clone() if contiguous else start.t().contiguous().t()
    ref = start.clone()
    ours.requires_grad_(True)
    ref.requires_grad_(True)
    opts = ((MapAdam([{"params": [ours], "lr": 0.01, "name": "x"}], eps=1e-15), ours),
            (torch.optim.Adam([ref], lr=0.01, eps=1e-15), ref))
    for _ in range(30):
        g = torch.randn(500, 3, generator=gen)
        for opt, p in opts:
            opt.zero_grad(set_to_none=True)
            (p * g).sum().backward()
            opt.step()
    moved = (ref - start).abs().max()
    assert moved > 0.1  # the steps went somewhere
    diff = (ours - ref).abs().max()
    assert diff < 1e-5 * moved if contiguous else diff == 0
    assert float(opts[0][0].state[ours]["step"]) == 30


def test_tracking_never_loads_torchs_compiler(synth_smooth):
    """The map's optimiser is the project's own: ``torch.optim``'s first optimiser imports ``torch._dynamo``, 1.8 s
    of the first frame of every run here."""
    import subprocess
    import sys

    code = ("import sys\nfrom rrto_slam.config import load_config\nfrom rrto_slam.data import open_source\n"
            "from rrto_slam.pipeline import track_sequence\n"
            f"track_sequence(open_source({str(synth_smooth)!r}, max_frames=3), load_config('fast'), None,"
            " progress=False)\nprint('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False", out.stdout + out.stderr
