import json

import cv2
import numpy as np
import torch

from rrto_slam import geometry
from rrto_slam.data import open_source
from rrto_slam.synthetic import STEP_M, camera_path, default_intrinsics, make_scene, render_view, write_sequence


def test_same_seed_same_sequence(tmp_path):
    a = write_sequence(tmp_path / "a", frames=3, width=40, height=30, seed=5, video=False)
    b = write_sequence(tmp_path / "b", frames=3, width=40, height=30, seed=5, video=False)
    assert a == b
    for name in ("rgb/000002.png", "depth/000001.png", "groundtruth.txt"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    c = write_sequence(tmp_path / "c", frames=3, width=40, height=30, seed=6, video=False)
    assert (tmp_path / "a" / "rgb/000000.png").read_bytes() != (tmp_path / "c" / "rgb/000000.png").read_bytes()
    assert c["seed"] == 6


def test_layout_and_contents(synth_smooth):
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.txt", "video.mp4", "scene.json"):
        assert (synth_smooth / name).is_file(), name
    meta = json.loads((synth_smooth / "scene.json").read_text())
    assert meta["frames"] == 12 and meta["path_length_m"] > 0
    raw = cv2.imread(str(synth_smooth / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (60, 80)


def test_depth_is_exact_z_of_the_surface(synth_smooth):
    src = open_source(synth_smooth)
    f = src[5]
    scene = make_scene(3)
    _, z = render_view(scene, src.intrinsics, f.pose_c2w, supersample=1)
    assert np.abs(f.depth - z).max() <= 0.5 / 5000 + 1e-6  # 16-bit quantisation only
    # back-projecting depth through the pose lands on the room / object surfaces: check the walls' bounds
    pts = src.intrinsics.backproject_depth(torch.from_numpy(f.depth).double()).reshape(-1, 3).numpy()
    world = pts @ f.pose_c2w[:3, :3].T + f.pose_c2w[:3, 3]
    assert np.all(np.abs(world) <= np.array([3.0, 1.5, 3.0]) + 1e-3)


def test_textures_are_not_flat(synth_smooth):
    img = open_source(synth_smooth)[0].rgb
    gray = img.mean(-1)
    # local contrast everywhere: every 10x10 block varies
    blocks = gray[:60, :80].reshape(6, 10, 8, 10).transpose(0, 2, 1, 3).reshape(48, 100)
    assert blocks.std(1).min() > 0.01
    assert np.abs(img[..., 0] - img[..., 1]).mean() > 0.01  # colour, not grey


def test_paths_smooth_and_jerky():
    smooth = camera_path(40, 0, "smooth")
    jerky = camera_path(40, 0, "jerky")
    for poses in (smooth, jerky):
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert np.all(steps < 2 * STEP_M) and steps.mean() > 0.5 * STEP_M
        rots = torch.from_numpy(poses[:, :3, :3])
        assert float(geometry.orthonormality_error(rots).max()) < 1e-12

    def turn_angles(poses):
        v = np.diff(poses[:, :3, 3], axis=0)
        v = v[np.linalg.norm(v, axis=1) > 0]  # the jerky path's jolts do not travel
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return np.degrees(np.arccos(np.clip((v[1:] * v[:-1]).sum(1), -1, 1)))

    def gaze_jumps(poses):  # degrees between consecutive optical axes
        z = poses[:, :3, 2]
        return np.degrees(np.arccos(np.clip((z[1:] * z[:-1]).sum(1), -1, 1)))

    assert turn_angles(smooth).max() < 10  # gentle curve
    assert (turn_angles(jerky) > 30).sum() >= 3  # several abrupt changes of direction
    jolts = np.flatnonzero(np.linalg.norm(np.diff(jerky[:, :3, 3], axis=0), axis=1) == 0)
    assert len(jolts) >= 3 and np.all(gaze_jumps(jerky)[jolts] > 3.5)  # the camera stops and its gaze jumps
    assert gaze_jumps(smooth).max() < 2


def test_default_intrinsics_are_centred():
    cam = default_intrinsics(160, 120)
    assert cam.cx == 79.5 and cam.cy == 59.5 and cam.fx == cam.fy


def test_speed_takes_every_kth_pose_of_a_longer_path(tmp_path):
    from rrto_slam.file_interface import read_tum_trajectory

    meta = write_sequence(tmp_path / "fast", frames=3, width=32, height=24, seed=2, video=False, speed=4)
    ts, poses = read_tum_trajectory(tmp_path / "fast" / "groundtruth.txt")
    assert np.allclose(poses, camera_path(12, 2)[::4], atol=1e-6) and meta["speed"] == 4
    assert np.allclose(np.diff(ts), 1 / 30, atol=1e-5)  # the frame rate stays: the camera moves 4x as fast


def test_forward_motion_looks_where_it_goes():
    poses = camera_path(120, 4, "forward")
    steps = np.diff(poses[:, :3, 3], axis=0)
    length = np.linalg.norm(steps, axis=1)
    assert np.allclose(length, STEP_M, rtol=0.02)  # arc-length parametrised: every frame travels STEP_M
    gaze = poses[:-1, :3, 2]  # optical axes in the world
    angle = np.degrees(np.arccos(np.clip((steps / length[:, None] * gaze).sum(1), -1, 1)))
    assert angle.max() < 5.0  # the travel is along the view (2 degrees of sway, 1.7 of pitch, the height's wobble)
    smooth = camera_path(120, 4, "smooth")
    sideways = np.degrees(np.arccos(np.clip((np.diff(smooth[:, :3, 3], axis=0) / STEP_M * smooth[:-1, :3, 2]).sum(1),
                                            -1, 1)))
    assert np.median(sideways) > 20.0  # what the other paths do instead
    scene = make_scene(4)
    objects_near = min(scene.spheres[:, 2] - scene.spheres[:, 3]) - poses[:, 2, 3].max()
    assert objects_near > 0.4 and np.all(np.abs(poses[:, :3, 3]) < scene.half - 0.5)  # clear of objects and walls


def test_a_large_room_is_farther_and_weak_texture_is_nearly_flat():
    cam = default_intrinsics(80, 60)
    pose = camera_path(2, 0, "smooth")[0]
    _, depth = render_view(make_scene(0), cam, pose, supersample=1)
    _, far = render_view(make_scene(0, room="large"), cam, pose, supersample=1)
    assert np.median(far) > 2.5 * np.median(depth)
    assert np.all(np.abs(make_scene(0, room="large").half) == 3 * np.array([3.0, 1.5, 3.0]))

    def detail(rgb):  # mean gradient magnitude of the grey image
        g = rgb.mean(-1)
        return float(np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean())

    rich, _ = render_view(make_scene(0), cam, pose)
    weak, _ = render_view(make_scene(0, texture="weak"), cam, pose)
    assert detail(weak) < 0.2 * detail(rich)
    # the objects keep their texture: a weak-textured frame that sees them is not flat
    assert weak.std() > 0.005


def test_room_and_texture_reach_the_files(tmp_path):
    from rrto_slam.cli import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--frames", "2", "--width", "40", "--height", "30",
                 "--no-video", "--room", "large", "--texture", "weak", "--motion", "forward"]) == 0
    meta = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert (meta["room"], meta["texture"], meta["motion"]) == ("large", "weak", "forward")
    from rrto_slam.file_interface import read_tum_trajectory

    _, ref = read_tum_trajectory(tmp_path / "s" / "groundtruth.txt")
    assert np.allclose(ref, camera_path(2, 0, "forward"), atol=1e-6)
