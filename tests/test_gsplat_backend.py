"""gsplat backend parity with the reference: runs only where gsplat and a CUDA device are present."""

import pytest
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.render import gsplat_available, render

pytestmark = pytest.mark.skipif(not gsplat_available(), reason="gsplat and a CUDA device are needed")


def test_gsplat_matches_torch_reference():
    from test_render import random_cloud

    cam = Intrinsics(60, 60, 31.5, 23.5, 64, 48)
    cloud = random_cloud(400, 0)
    pose = torch.eye(4)
    ref = render(cloud, cam, pose, backend="torch")
    out = render(cloud.to("cuda"), cam, pose.cuda(), backend="gsplat")
    # gsplat may cut splats off at 3 sigma where rrto-slam keeps them to alpha = 1/255 (up to ~0.011 x opacity
    # at the fringe), so compare the mean tightly and the maximum at that fringe level
    for a, b in ((ref.rgb, out.rgb.cpu()), (ref.alpha, out.alpha.cpu()), (ref.depth, out.depth.cpu())):
        assert (a - b).abs().mean() < 1e-3
        assert (a - b).abs().max() < 0.05
