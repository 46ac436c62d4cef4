import math

import pytest
import torch

from rrto_slam.camera import Intrinsics, IntrinsicsError


def test_scaling_follows_pixel_centres():
    cam = Intrinsics(585, 585, 320, 240, 640, 480)
    small = cam.scaled(160, 120)
    assert (small.fx, small.fy, small.width, small.height) == (146.25, 146.25, 160, 120)
    # the centre of the image stays the centre: (W0 - 1)/2 -> (W - 1)/2
    centred = Intrinsics(500, 500, 319.5, 239.5, 640, 480).scaled(160, 120)
    assert centred.cx == pytest.approx(79.5) and centred.cy == pytest.approx(59.5)
    back = small.scaled(640, 480)
    assert back.cx == pytest.approx(320) and back.fx == pytest.approx(585)


def test_from_fov():
    cam = Intrinsics.from_fov(160, 120, 90.0)
    assert cam.fx == pytest.approx(80.0) and cam.cx == pytest.approx(79.5)
    assert Intrinsics.from_fov(160, 120, 60.0, axis="y").fy == pytest.approx(60 / math.tan(math.radians(30)))


def test_parse_and_file(tmp_path):
    cam = Intrinsics.parse("146.25,146.25,80,60", 160, 120)
    assert cam.to_string() == "146.25,146.25,80,60"
    (tmp_path / "k.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    assert Intrinsics.from_file(tmp_path / "k.txt", 640, 480).fx == 585
    (tmp_path / "four.txt").write_text("1,2,3,4")
    assert Intrinsics.from_file(tmp_path / "four.txt", 8, 8).cy == 4


def test_seven_scenes_intrinsics_file(seven_scenes):
    cam = Intrinsics.from_file(seven_scenes / "camera-intrinsics.txt", 640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (585, 585, 320, 240)


@pytest.mark.parametrize(
    "args",
    [(0, 1, 4, 4, 8, 8), (1, -1, 4, 4, 8, 8), (1, 1, 9, 4, 8, 8), (1, 1, 4, -3, 8, 8), (1, 1, 4, 4, 0, 8),
     (float("nan"), 1, 4, 4, 8, 8)],
)
def test_impossible_intrinsics_are_rejected(args):
    with pytest.raises(IntrinsicsError):
        Intrinsics(*args)


def test_bad_intrinsics_text(tmp_path):
    with pytest.raises(IntrinsicsError, match="four numbers"):
        Intrinsics.parse("1,2,3", 8, 8)
    with pytest.raises(IntrinsicsError, match="four numbers"):
        Intrinsics.parse("a,b,c,d", 8, 8)
    (tmp_path / "bad.txt").write_text("1 2 3 4 5")
    with pytest.raises(IntrinsicsError, match="bad.txt"):
        Intrinsics.from_file(tmp_path / "bad.txt", 8, 8)
    with pytest.raises(IntrinsicsError, match="not found"):
        Intrinsics.from_file(tmp_path / "missing.txt", 8, 8)


def test_project_unproject_round_trip():
    cam = Intrinsics(100, 110, 40, 30, 80, 60)
    uv = torch.rand(50, 2, dtype=torch.float64) * torch.tensor([80.0, 60.0], dtype=torch.float64)
    z = torch.rand(50, dtype=torch.float64) + 0.5
    pts = cam.unproject(uv, z)
    assert torch.allclose(cam.project(pts), uv, atol=1e-10)
    grid = cam.backproject_depth(torch.full((60, 80), 2.0, dtype=torch.float64))
    assert grid.shape == (60, 80, 3)
    assert torch.allclose(cam.project(grid), cam.pixel_grid(torch.float64), atol=1e-10)
