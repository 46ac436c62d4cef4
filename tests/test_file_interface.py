import struct

import numpy as np
import pytest
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapImage,
    ColmapModel,
    colmap_camera_from_intrinsics,
    read_colmap_model,
    read_tum_trajectory,
    write_colmap_text,
    write_tum_trajectory,
)
from rrto_slam.trajectory import associate


def _random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return geometry.se3_exp(torch.from_numpy(rng.normal(size=(n, 6)))).numpy()


def test_tum_round_trip(tmp_path):
    poses = _random_poses(20)
    ts = np.arange(20) * 0.033 + 1305031102.175304
    write_tum_trajectory(tmp_path / "t.txt", ts, poses)
    ts2, poses2 = read_tum_trajectory(tmp_path / "t.txt")
    assert np.allclose(ts2, ts, atol=1e-6)
    assert np.abs(poses2 - poses).max() < 1e-8


def test_reads_real_tum_file(evo_trajectories):
    ts, poses = read_tum_trajectory(evo_trajectories / "freiburg1_xyz-groundtruth.txt")
    assert len(ts) > 100 and poses.shape == (len(ts), 4, 4)
    assert (geometry.orthonormality_error(torch.from_numpy(poses[:, :3, :3])) < 1e-6).all()


@pytest.mark.parametrize(
    "line, message",
    [("1.0 2 3 4 0 0 0", "expected 8 columns"), ("1.0 2 x 4 0 0 0 1", "non-numeric"),
     ("1.0 2 nan 4 0 0 0 1", "NaN"), ("1.0 2 3 4 0 0 0 3", "quaternion norm")],
)
def test_malformed_tum_names_file_and_line(tmp_path, line, message):
    f = tmp_path / "bad.txt"
    f.write_text("# comment\n0.0 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(InputError, match=message) as err:
        read_tum_trajectory(f)
    assert "bad.txt:3" in str(err.value)


def test_associate_nearest_within_max_difference():
    ref = np.array([0.0, 0.1, 0.2, 0.5])
    idx = associate(np.array([0.01, 0.14, 0.35, 0.51, -1.0]), ref, 0.02)
    assert idx.tolist() == [0, -1, -1, 3, -1]
    assert associate(np.array([0.16]), ref, 0.05).tolist() == [2]


def _colmap_model():
    cam = colmap_camera_from_intrinsics(1, Intrinsics(300, 310, 159.5, 119.5, 320, 240))
    poses = _random_poses(4, seed=1)
    images = [ColmapImage(i + 1, f"img{i * 5}.png", 1, poses[i]) for i in range(4)]
    pts = np.random.default_rng(0).normal(size=(10, 3))
    return ColmapModel({1: cam}, images, pts, np.full((10, 3), 128, np.uint8))


def test_colmap_text_round_trip(tmp_path):
    model = _colmap_model()
    write_colmap_text(tmp_path, model)
    back = read_colmap_model(tmp_path)
    intr = back.cameras[1].intrinsics()
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == pytest.approx((300, 310, 159.5, 119.5))
    assert [im.name for im in back.images] == ["img0.png", "img5.png", "img10.png", "img15.png"]
    for a, b in zip(model.images, back.images):
        assert np.abs(a.world_to_camera - b.world_to_camera).max() < 1e-9
    assert np.allclose(back.points_xyz, model.points_xyz, atol=1e-6)


def write_colmap_binary(d, model):
    """COLMAP's binary layout (cameras.bin, images.bin), written here only to test the reader."""
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(model.cameras)))
        for cam in model.cameras.values():
            f.write(struct.pack("<iiQQ", cam.camera_id, 1, cam.width, cam.height))
            f.write(struct.pack("<4d", *cam.params))
    with open(d / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(model.images)))
        for im in model.images:
            q = geometry.rotmat_to_quat(torch.from_numpy(im.world_to_camera[:3, :3].copy())).numpy()
            t = im.world_to_camera[:3, 3]
            f.write(struct.pack("<idddddddi", im.image_id, q[3], q[0], q[1], q[2], *t, im.camera_id))
            f.write(im.name.encode() + b"\0")
            f.write(struct.pack("<Q", 1) + struct.pack("<ddq", 1.0, 2.0, -1))


def test_colmap_binary_reader(tmp_path):
    model = _colmap_model()
    write_colmap_binary(tmp_path / "sparse" / "0", model)
    back = read_colmap_model(tmp_path / "sparse" / "0")
    assert len(back.images) == 4 and back.cameras[1].model == "PINHOLE"
    for a, b in zip(model.images, back.images):
        assert np.abs(a.world_to_camera - b.world_to_camera).max() < 1e-12


def test_truncated_colmap_binary(tmp_path):
    write_colmap_binary(tmp_path, _colmap_model())
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:40])
    with pytest.raises(InputError, match="truncated"):
        read_colmap_model(tmp_path)


def test_colmap_models_agree_with_pycolmap(tmp_path):
    """What export writes loads in COLMAP (pycolmap) with the same poses and camera, and a model COLMAP writes
    (binary, COLMAP 4's layout with rigs and frames) reads back here the same."""
    import pycolmap

    model = _colmap_model()
    write_colmap_text(tmp_path / "ours", model)
    rec = pycolmap.Reconstruction(tmp_path / "ours")
    assert rec.num_reg_images() == 4 and rec.num_points3D() == 10
    assert rec.cameras[1].model.name == "PINHOLE" and np.allclose(rec.cameras[1].params, model.cameras[1].params)
    for im in model.images:
        w2c = np.eye(4)
        w2c[:3] = rec.find_image_with_name(im.name).cam_from_world().matrix()
        assert np.abs(w2c - im.world_to_camera).max() < 1e-9
    (tmp_path / "colmap").mkdir()
    rec.write_binary(tmp_path / "colmap")
    assert (tmp_path / "colmap" / "rigs.bin").is_file()
    back = read_colmap_model(tmp_path / "colmap")
    assert [im.name for im in back.images] == [im.name for im in model.images]
    for a, b in zip(model.images, back.images):
        assert np.abs(a.world_to_camera - b.world_to_camera).max() < 1e-9
    assert np.allclose(back.points_xyz, model.points_xyz, atol=1e-6)
