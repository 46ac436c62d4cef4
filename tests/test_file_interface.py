import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    opencv_principal_point,
    read_colmap_model,
    read_tum_trajectory,
    write_colmap_model,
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
    cam = ColmapCamera.pinhole(1, Intrinsics(300, 310, 159.5, 119.5, 320, 240))
    poses = _random_poses(4, seed=1)
    images = [ColmapImage(i + 1, f"img{i * 5}.png", 1, poses[i]) for i in range(4)]
    pts = np.random.default_rng(0).normal(size=(10, 3))
    return ColmapModel({1: cam}, images, pts, np.full((10, 3), 128, np.uint8))


def test_colmap_text_round_trip(tmp_path):
    model = _colmap_model()
    write_colmap_model(tmp_path, model)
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


@pytest.mark.parametrize("layout", ["colmap4", "colmap3"])
def test_truncated_colmap_binary(tmp_path, layout):
    """Cut anywhere, every file of a binary model is refused as truncated (COLMAP's own reader loops forever on an
    images.bin cut inside a name and reads a cut cameras.bin as zero parameters)."""
    model = _colmap_model()
    write_colmap_model(tmp_path, model, binary=True) if layout == "colmap4" else write_colmap_binary(tmp_path, model)
    for f in sorted(tmp_path.iterdir()):
        full = f.read_bytes()
        for cut in range(0, len(full), 5):
            f.write_bytes(full[:cut])
            with pytest.raises(InputError, match=rf"{f.name}: truncated COLMAP binary file"):
                read_colmap_model(tmp_path)
        f.write_bytes(full)
    assert len(read_colmap_model(tmp_path).images) == 4


def test_a_corrupt_count_in_a_colmap_binary_is_refused(tmp_path):
    """A count no file could hold (a flipped bit in an image's number of 2D points) is refused as the file's end
    being passed, however large."""
    write_colmap_model(tmp_path, _colmap_model(), binary=True)
    data = bytearray((tmp_path / "images.bin").read_bytes())
    at = 8 + struct.calcsize("<I7dI") + len(b"img0.png") + 1  # the first image's number of 2D points
    data[at:at + 8] = struct.pack("<Q", 1 << 62)
    (tmp_path / "images.bin").write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"images\.bin: truncated COLMAP binary file"):
        read_colmap_model(tmp_path)

def test_colmap_models_agree_with_pycolmap(tmp_path):
    """What export writes loads in COLMAP (pycolmap) with the same poses and camera, and a model COLMAP writes
    (binary, COLMAP 4's layout with rigs and frames) reads back here the same."""
    import pycolmap

    model = _colmap_model()
    write_colmap_model(tmp_path / "ours", model)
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


@pytest.mark.parametrize("model, params, focal, centre, distortion", [
    ("SIMPLE_PINHOLE", [300, 160, 120], (300, 300), (159.5, 119.5), None),
    ("PINHOLE", [300, 310, 160, 120], (300, 310), (159.5, 119.5), None),
    ("SIMPLE_RADIAL", [300, 160, 121, -0.1], (300, 300), (159.5, 120.5), (-0.1, 0.0, 0.0, 0.0)),
    ("RADIAL", [300, 160, 120, -0.1, 0.02], (300, 300), (159.5, 119.5), (-0.1, 0.02, 0.0, 0.0)),
    ("OPENCV", [300, 310, 161, 120, -0.1, 0.02, 1e-3, 2e-3], (300, 310), (160.5, 119.5),
     (-0.1, 0.02, 1e-3, 2e-3)),
    ("FULL_OPENCV", [300, 310, 160, 120, -0.1, 0.02, 1e-3, 2e-3, 0.01, -0.05, 0.01, 2e-3], (300, 310),
     (159.5, 119.5), (-0.1, 0.02, 1e-3, 2e-3, 0.01, -0.05, 0.01, 2e-3)),
    ("OPENCV_FISHEYE", [300, 310, 160, 120, 0.1, 0, 0, 0], (300, 310), (159.5, 119.5), None),
    ("FOV", [300, 310, 160, 120, 0.9], (300, 310), (159.5, 119.5), None),
    ("THIN_PRISM_FISHEYE", [300, 310, 160, 120] + [0.01] * 8, (300, 310), (159.5, 119.5), None),
])
@pytest.mark.parametrize("binary", [False, True])
def test_colmap_camera_models_round_trip_with_their_distortion(tmp_path, model, params, focal, centre,
                                                               distortion, binary):
    """Every camera model goes through the writer and reader with all its parameters (distortion kept), its
    pinhole part in the OpenCV pixel convention and its radial-tangential part as OpenCV coefficients."""
    base = _colmap_model()
    cam = ColmapCamera(3, model, 320, 240, np.array(params, np.float64))
    images = [ColmapImage(im.image_id, im.name, 3, im.world_to_camera) for im in base.images]
    write_colmap_model(tmp_path, ColmapModel({3: cam}, images, base.points_xyz, base.points_rgb), binary=binary)
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted(
        f"{n}{'.bin' if binary else '.txt'}" for n in ("cameras", "images", "points3D", "rigs", "frames"))
    back = read_colmap_model(tmp_path)
    got = back.cameras[3]
    assert got.model == model and np.array_equal(got.params, cam.params)
    intr = got.intrinsics()
    assert (intr.fx, intr.fy) == focal and (intr.cx, intr.cy) == centre and (intr.width, intr.height) == (320, 240)
    assert got.opencv_distortion() == distortion
    assert got.has_distortion == (model not in ("SIMPLE_PINHOLE", "PINHOLE"))
    for a, b in zip(images, back.images):
        assert b.camera_id == 3 and np.abs(a.world_to_camera - b.world_to_camera).max() < 1e-12
    assert np.array_equal(back.points_rgb, base.points_rgb) and np.abs(back.points_xyz - base.points_xyz).max() < 1e-9


def test_the_half_pixel_shift_is_one_function():
    assert opencv_principal_point(160.0, 120.0) == (159.5, 119.5)
    assert opencv_principal_point(*opencv_principal_point(160.0, 120.0), to_colmap=True) == (160.0, 120.0)
    cam = ColmapCamera.pinhole(1, Intrinsics(300, 310, 159.5, 119.5, 320, 240))
    assert cam.model == "PINHOLE" and cam.params.tolist() == [300, 310, 160, 120]


def test_colmap_text_image_with_an_undefined_camera(tmp_path):
    write_colmap_model(tmp_path, _colmap_model())
    images = tmp_path / "images.txt"
    rows = images.read_text().splitlines()
    first = next(i for i, r in enumerate(rows) if not r.startswith("#"))
    parts = rows[first].split()
    rows[first] = " ".join(parts[:8] + ["7"] + parts[9:])
    images.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=rf"images\.txt:{first + 1}: image 'img0.png' refers to camera 7"):
        read_colmap_model(tmp_path)


def test_a_colmap_model_without_points(tmp_path):
    """points3D is optional (pycolmap wants it: an empty one is staged elsewhere, nothing written here)."""
    write_colmap_model(tmp_path, _colmap_model())
    (tmp_path / "points3D.txt").unlink()
    before = sorted(f.name for f in tmp_path.iterdir())
    back = read_colmap_model(tmp_path)
    assert len(back.images) == 4 and back.points_xyz.shape == (0, 3)
    assert sorted(f.name for f in tmp_path.iterdir()) == before


def test_a_colmap_model_written_cut_short_is_refused_and_leaves_nothing(tmp_path, monkeypatch):
    """COLMAP's writer does not check its streams (a full disk cuts a file silently): the files are read back, a
    cut one is refused before pycolmap's reader could loop on it, and nothing is left in the folder."""
    import rrto_slam.file_interface as fi

    real = fi.pycolmap

    class CutWriter:
        def __init__(self, *args):
            self._rec = real.Reconstruction(*args)

        def __getattr__(self, name):
            return getattr(self._rec, name)

        def write_binary(self, path):
            self._rec.write_binary(path)
            images = Path(path) / "images.bin"
            images.write_bytes(images.read_bytes()[:-7])

    class Module:
        Reconstruction = CutWriter

        def __getattr__(self, name):
            return getattr(real, name)

    monkeypatch.setattr(fi, "pycolmap", Module())
    out = tmp_path / "model"
    with pytest.raises(OSError, match="could not write the model .*truncated COLMAP binary file"):
        write_colmap_model(out, _colmap_model(), binary=True)
    assert list(out.iterdir()) == []
