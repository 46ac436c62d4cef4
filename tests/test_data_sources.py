import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics
from rrto_slam.data import (
    INVALID_DEPTH,
    ColmapSource,
    ImageFolderSource,
    SevenScenesSource,
    TumRgbdSource,
    VideoSource,
    open_source,
    parse_resolution,
)
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    read_tum_trajectory,
    write_colmap_model,
)


def test_seven_scenes_dev_stride_and_resolution(seven_scenes):
    src = open_source(seven_scenes, stride=5, resolution=(160, 120))
    assert isinstance(src, SevenScenesSource)
    assert len(src) == 60 and src.has_depth and src.has_poses
    assert src.intrinsics.fx == pytest.approx(132.5) and src.intrinsics.width == 160  # the colour camera
    f = src[3]
    assert f.index == 15 and f.timestamp == pytest.approx(15 / 30)
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.float32 and 0 <= f.rgb.min() and f.rgb.max() <= 1
    assert f.depth.shape == (120, 160) and f.depth.dtype == np.float32
    assert (f.depth == INVALID_DEPTH).any() and 0.3 < np.median(f.depth[f.depth > 0]) < 5.0
    rot = torch.from_numpy(f.pose_c2w[:3, :3])
    assert float(geometry.orthonormality_error(rot)) < 1e-12  # re-orthonormalised
    raw = np.loadtxt(seven_scenes / "frame-000015.pose.txt")
    as_recorded = open_source(seven_scenes, stride=5, resolution=(160, 120), raw_depth=True)[3].pose_c2w
    assert np.abs(as_recorded - raw).max() < 1e-3


def test_seven_scenes_max_frames_and_native_size(seven_scenes):
    src = open_source(seven_scenes, max_frames=3)
    assert len(src) == 3 and src.resolution == (640, 480)
    frames = list(src)
    assert [fr.index for fr in frames] == [0, 1, 2]
    assert frames[0].depth.max() < 10.0  # 65535 "no measurement" is masked, not 65.5 m


def test_synthetic_tum_layout_has_exact_depth_and_poses(synth_smooth):
    src = open_source(synth_smooth)
    assert isinstance(src, TumRgbdSource) and src.has_depth and src.has_poses
    meta = json.loads((synth_smooth / "scene.json").read_text())
    assert src.intrinsics.fx == pytest.approx(meta["intrinsics"][0])
    f = src[2]
    assert f.depth.shape == (60, 80) and (f.depth > 0).all()
    _, gt = read_tum_trajectory(synth_smooth / "groundtruth.txt")
    assert np.abs(f.pose_c2w - gt[2]).max() < 1e-8


def test_tum_depth_association_and_missing_depth(tmp_path, synth_smooth):
    d = tmp_path / "tum"
    shutil.copytree(synth_smooth, d)
    # shift depth timestamps by 10 ms: still associated; drop one depth line: that frame gets no measurement
    lines = (d / "depth.txt").read_text().splitlines()
    shifted = [lines[0]] + [f"{float(ln.split()[0]) + 0.01:.6f} {ln.split()[1]}" for ln in lines[1:]
                            if "000004" not in ln]
    (d / "depth.txt").write_text("\n".join(shifted) + "\n")
    src = TumRgbdSource(d)
    assert (src[3].depth > 0).all()
    assert (src[4].depth == INVALID_DEPTH).all()


def test_tum_benchmark_intrinsics_by_folder_name(tmp_path, synth_smooth):
    d = tmp_path / "rgbd_dataset_freiburg1_xyz"
    shutil.copytree(synth_smooth, d)
    (d / "intrinsics.txt").unlink()
    src = TumRgbdSource(d)
    assert src.input_intrinsics.fx == pytest.approx(517.3 * 80 / 640)
    assert src.distortion is not None  # freiburg1's lens: tracked on the undistorted pinhole camera
    assert TumRgbdSource(d, distortion=()).intrinsics.fx == pytest.approx(517.3 * 80 / 640)


def test_video_source_reads_frames_lazily_and_resizes(synth_smooth):
    src = open_source(synth_smooth / "video.mp4", stride=2, resolution=(40, 30))
    assert isinstance(src, VideoSource)
    assert len(src) == 6 and not src.has_depth
    assert src.intrinsics.width == 40 and src.intrinsics.fx == pytest.approx(
        json.loads((synth_smooth / "scene.json").read_text())["intrinsics"][0] / 2)
    frames = list(src)
    assert [f.index for f in frames] == [0, 2, 4, 6, 8, 10]
    assert frames[1].rgb.shape == (30, 40, 3)
    png = cv2.cvtColor(cv2.imread(str(synth_smooth / "rgb" / "000004.png")), cv2.COLOR_BGR2RGB)
    png = cv2.resize(png, (40, 30), interpolation=cv2.INTER_AREA) / 255.0
    assert np.abs(frames[2].rgb - png).mean() < 0.03  # lossy codec, same frame
    assert np.abs(src[1].rgb - frames[1].rgb).max() == 0  # random access equals sequential


def test_video_without_intrinsics_guesses_fov(tmp_path, synth_smooth, caplog):
    shutil.copy(synth_smooth / "video.mp4", tmp_path / "clip.mp4")
    src = VideoSource(tmp_path / "clip.mp4")
    assert "guessing a 79 degree" in caplog.text
    assert src.intrinsics.fx == pytest.approx(Intrinsics.from_fov(80, 60, 79.0).fx)


def test_corrupt_video_is_a_clear_error(tmp_path):
    (tmp_path / "notes.mp4").write_text("this is not a video\n")
    with pytest.raises(InputError, match="not a readable video"):
        open_source(tmp_path / "notes.mp4")


def test_image_folder_natural_sort(tmp_path, synth_smooth):
    for k in (0, 1, 2, 10):
        shutil.copy(synth_smooth / "rgb" / f"{k:06d}.png", tmp_path / f"img{k}.png")
    src = open_source(tmp_path)
    assert isinstance(src, ImageFolderSource)
    assert [p.name for p in src._files] == ["img0.png", "img1.png", "img2.png", "img10.png"]
    assert len(list(src)) == 4


def test_image_folder_with_mixed_sizes_names_the_file(tmp_path):
    cv2.imwrite(str(tmp_path / "a1.png"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a2.png"), np.zeros((21, 30, 3), np.uint8))
    with pytest.raises(InputError, match="a2.png: image is 30x21, the folder's first .a1.png. is 30x20"):
        open_source(tmp_path, intrinsics=Intrinsics(20, 20, 15, 10, 30, 20))  # from the headers, before tracking


def test_depth_of_other_resolution_is_rejected(tmp_path, synth_smooth):
    d = tmp_path / "tum"
    shutil.copytree(synth_smooth, d)
    cv2.imwrite(str(d / "depth" / "000001.png"), np.ones((30, 40), np.uint16))
    with pytest.raises(InputError, match="depth is 40x30 but colour is 80x60"):
        open_source(d)[1]


def _write_colmap_scene(root, synth_smooth, n=5):
    (root / "images").mkdir(parents=True)
    _, gt = read_tum_trajectory(synth_smooth / "groundtruth.txt")
    cam = Intrinsics.from_file(synth_smooth / "intrinsics.txt", 80, 60)
    images = []
    for k in range(n):
        shutil.copy(synth_smooth / "rgb" / f"{k:06d}.png", root / "images" / f"frame{k}.png")
        images.append(ColmapImage(k + 1, f"frame{k}.png", 1, np.linalg.inv(gt[k])))
    write_colmap_model(root / "sparse" / "0", ColmapModel({1: ColmapCamera.pinhole(1, cam)}, images))
    return gt, cam


def test_colmap_layout(tmp_path, synth_smooth):
    gt, cam = _write_colmap_scene(tmp_path / "scene", synth_smooth)
    src = open_source(tmp_path / "scene")
    assert isinstance(src, ColmapSource) and len(src) == 5
    assert src.intrinsics.cx == pytest.approx(cam.cx) and src.intrinsics.fx == pytest.approx(cam.fx)
    assert np.abs(src[3].pose_c2w - gt[3]).max() < 1e-8


@pytest.mark.parametrize("content, message", [("1 2 3", "16 numbers"), ("a " * 16, "non-numeric")])
def test_malformed_seven_scenes_pose(tmp_path, synth_smooth, content, message):
    cv2.imwrite(str(tmp_path / "frame-000000.color.png"), cv2.imread(str(synth_smooth / "rgb" / "000000.png")))
    (tmp_path / "frame-000000.pose.txt").write_text(content)
    with pytest.raises(InputError, match=message):
        open_source(tmp_path)[0]


def test_far_from_orthonormal_rotation_is_rejected(tmp_path, synth_smooth):
    cv2.imwrite(str(tmp_path / "frame-000000.color.png"), cv2.imread(str(synth_smooth / "rgb" / "000000.png")))
    pose = np.eye(4)
    pose[0, 0] = 1.3
    np.savetxt(tmp_path / "frame-000000.pose.txt", pose)
    with pytest.raises(InputError, match="not a rotation"):
        open_source(tmp_path)[0]


def test_detection_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_source(tmp_path / "missing")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(InputError, match="not a video"):
        open_source(tmp_path / "x.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="nothing recognised"):
        open_source(tmp_path / "empty")


def test_resolution_parsing_and_limits(synth_smooth):
    assert parse_resolution("160x120") == (160, 120)
    with pytest.raises(InputError):
        parse_resolution("160*120")
    with pytest.raises(InputError, match="larger than the source"):
        open_source(synth_smooth, resolution=(160, 120))
    with pytest.raises(InputError, match="stride"):
        open_source(synth_smooth, stride=0)


def test_near_orthonormal_rotations_are_repaired_with_one_warning(tmp_path, synth_smooth, caplog):
    rot = cv2.Rodrigues(np.array([0.1, 0.2, 0.3]))[0]
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.color.png"), np.zeros((20, 30, 3), np.uint8))
        pose = np.eye(4)
        pose[:3, :3] = rot * (1 + 2e-4)  # as 7-Scenes ships them: orthonormal to ~1e-4
        np.savetxt(tmp_path / f"frame-{k:06d}.pose.txt", pose)
    with caplog.at_level("WARNING"):
        _, poses = open_source(tmp_path).reference_poses()
    assert np.abs(poses[:, :3, :3].transpose(0, 2, 1) @ poses[:, :3, :3] - np.eye(3)).max() < 1e-12
    assert np.abs(poses[0, :3, :3] - rot).max() < 1e-9
    assert sum("re-orthonormalised" in r.message for r in caplog.records) == 1


@pytest.mark.parametrize("line, message", [
    ("1 1 0 0 0 0 0 0 1", "expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'"),
    ("1 1 0 0 0 nan 0 0 1 frame0.png", "NaN"),
    ("1 1 0 0 x 0 0 0 1 frame0.png", "non-numeric"),
])
def test_malformed_colmap_images_file(tmp_path, synth_smooth, line, message):
    _write_colmap_scene(tmp_path / "scene", synth_smooth, n=2)
    images = tmp_path / "scene" / "sparse" / "0" / "images.txt"
    rows = [r for r in images.read_text().splitlines() if not r.startswith("#")]
    images.write_text("\n".join([line, ""] + rows[2:]) + "\n")
    with pytest.raises(InputError, match=message):
        open_source(tmp_path / "scene")


def _two_planes_depth(cam: Intrinsics, centre: np.ndarray) -> np.ndarray:
    """Ray-cast z-depth (in the depth camera's axes) from a camera at ``centre`` (depth-camera coordinates, no
    rotation): a 0.4 m square at z = 1 in front of a wall at z = 3."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    dx, dy = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    z_wall, z_near = 3.0 - centre[2], 1.0 - centre[2]
    x, y = centre[0] + dx * z_near, centre[1] + dy * z_near
    near = (np.abs(x) < 0.2) & (np.abs(y) < 0.2)
    return np.where(near, z_near, z_wall)


def test_depth_registration_reprojects_into_the_colour_camera():
    from rrto_slam.data.registration import DepthRegistration

    depth_cam = Intrinsics(150.0, 150.0, 80.0, 60.0, 160, 120)
    colour_cam = Intrinsics(135.0, 135.0, 79.0, 61.0, 160, 120)
    t = np.array([-0.05, 0.01, 0.0])
    reg = DepthRegistration(depth_cam, colour_cam, tuple(t))
    recorded = _two_planes_depth(depth_cam, np.zeros(3)).astype(np.float32)
    warped = reg.warp(recorded)
    truth = _two_planes_depth(colour_cam, -t)  # the colour camera sits at -t in depth-camera coordinates
    hit = warped > 0
    assert hit.mean() > 0.6  # the colour camera sees wider than the depth camera: its border stays empty
    # the near square occludes the wall behind it: where both land on a pixel the nearest wins
    agree = np.abs(warped - truth) < 1e-6
    assert agree[hit].mean() > 0.97  # the rest: one-pixel rounding at the square's outline
    assert not hit[:, :5].any() and not hit[:, -5:].any()  # outside the depth camera's view
    pose = np.eye(4)
    assert np.allclose(reg.colour_pose(pose)[:3, 3], -t)


def test_seven_scenes_depth_registered_to_colour_by_default(seven_scenes):
    reg = open_source(seven_scenes, stride=100, resolution=(160, 120))
    raw = open_source(seven_scenes, stride=100, resolution=(160, 120), raw_depth=True)
    assert reg.registration is not None and raw.registration is None
    assert reg.intrinsics.fx == pytest.approx(530 / 4) and raw.intrinsics.fx == pytest.approx(585 / 4)
    f_reg, f_raw = reg[1], raw[1]
    assert np.array_equal(f_reg.rgb, f_raw.rgb)
    # reference poses move from the depth camera to the colour camera, 2.5 cm along the camera's x axis
    offset = f_raw.pose_c2w[:3, :3].T @ (f_reg.pose_c2w[:3, 3] - f_raw.pose_c2w[:3, 3])
    assert np.allclose(offset, [0.025, 0, 0], atol=1e-9)
    assert np.allclose(f_reg.pose_c2w[:3, :3], f_raw.pose_c2w[:3, :3])
    assert 0.6 < (f_reg.depth > 0).mean() < (f_raw.depth > 0).mean()



def test_seven_scenes_depth_of_another_size_is_named_before_registration(tmp_path):
    d = tmp_path / "scene"
    d.mkdir()
    cv2.imwrite(str(d / "frame-000000.color.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(d / "frame-000000.depth.png"), np.full((24, 32), 1000, np.uint16))
    src = open_source(d)
    assert src.registration is not None
    with pytest.raises(InputError, match=r"frame-000000\.depth\.png: depth is 32x24 but colour is 64x48"):
        src[0]
