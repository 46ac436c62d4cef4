"""Every file format rrto-slam reads or writes: TUM trajectories, COLMAP models, intrinsics files.

Pose conventions at this boundary:
- TUM files hold camera-to-world poses ``timestamp tx ty tz qx qy qz qw``; functions here take and return
  camera-to-world 4x4 float64 arrays.
- COLMAP ``images.txt`` / ``images.bin`` hold world-to-camera poses ``qw qx qy qz tx ty tz``; the reader returns
  them as world-to-camera 4x4 (named ``world_to_camera``).
- COLMAP puts the centre of the top-left pixel at (0.5, 0.5); rrto-slam (OpenCV) puts it at (0, 0). The reader
  subtracts 0.5 from the principal point and the writer adds it back.

Malformed files raise :class:`~rrto_slam.errors.InputError` naming the file and line.
"""

from __future__ import annotations

import errno
import os
import re
import struct
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics
from rrto_slam.errors import DiskFullError, InputError

# -- TUM trajectories ---------------------------------------------------------------------------------------


def _numeric_rows(path: Path, min_cols: int) -> list[tuple[int, list[str]]]:
    """Non-comment lines of a whitespace/comma separated file with at least ``min_cols`` fields."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < min_cols:
            raise InputError(f"{path}:{lineno}: expected {min_cols} columns, found {len(parts)}")
        rows.append((lineno, parts))
    return rows


def _floats(path: Path, lineno: int, parts: list[str]) -> np.ndarray:
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}:{lineno}: non-numeric value in {' '.join(parts)!r}") from None
    if not np.all(np.isfinite(vals)):
        raise InputError(f"{path}:{lineno}: NaN or infinite value")
    return vals


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory. Returns ``timestamps (N,)`` and camera-to-world poses ``(N, 4, 4)`` float64."""
    path = Path(path)
    rows = _numeric_rows(path, 8)
    if not rows:
        raise InputError(f"{path}: no poses in trajectory file")
    for lineno, parts in rows:
        if len(parts) != 8:
            raise InputError(f"{path}:{lineno}: expected 8 columns (timestamp tx ty tz qx qy qz qw), found "
                             f"{len(parts)}")
    data = np.stack([_floats(path, n, p) for n, p in rows])
    quat = np.stack([check_quaternion(q, f"{path}:{n}") for q, (n, _) in zip(data[:, 4:8], rows)])
    rot = geometry.quat_to_rotmat(torch.from_numpy(quat)).numpy()
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses


def ambiguous_stamps(path: str | Path) -> dict[float, tuple[int, int]]:
    """Timestamps a TUM file gives two different poses, with the two line numbers. Such files exist (the TUM
    benchmark's fr2/desk ground truth holds one); pairing a pose with such a timestamp depends on line order."""
    path = Path(path)
    rows = _numeric_rows(path, 8)
    seen: dict[float, tuple[int, list[str]]] = {}
    out = {}
    for lineno, parts in rows:
        t = float(parts[0])
        if t in seen and seen[t][1] != parts[1:] and t not in out:
            out[t] = (seen[t][0], lineno)
        seen.setdefault(t, (lineno, parts[1:]))
    return out


QUATERNION_TOLERANCE = 1e-2  # |norm - 1| accepted (and normalised) in every format that stores quaternions


def check_quaternion(q: np.ndarray, where: str) -> np.ndarray:
    """A unit quaternion from a file: refused when its norm is further than 1e-2 from 1, else normalised."""
    norm = float(np.linalg.norm(q))
    if abs(norm - 1) > QUATERNION_TOLERANCE:
        raise InputError(f"{where}: quaternion norm {norm:.4f} is not 1 (allowed: within "
                         f"{QUATERNION_TOLERANCE:g})")
    return np.asarray(q, dtype=np.float64) / norm


def format_timestamp(ts: float) -> str:
    """A timestamp at full precision: TUM's six decimals where they hold it exactly, else every digit the float
    has (``repr``), so reading the text back gives the same number."""
    ts = float(ts)
    text = f"{ts:.6f}"
    return text if float(text) == ts else repr(ts)


def format_tum_trajectory(timestamps: np.ndarray, poses_c2w: np.ndarray) -> str:
    """TUM text for camera-to-world poses ``(N, 4, 4)`` and timestamps ``(N,)``: 12 decimals, so a metric read back
    from the file equals the one computed from the poses in memory (at 9, a quaternion's rounding moved the RPE of
    a 0.05-degree rotation by 1e-6 of itself)."""
    poses_c2w = np.asarray(poses_c2w, dtype=np.float64)
    quat = geometry.rotmat_to_quat(torch.from_numpy(poses_c2w[:, :3, :3].copy())).numpy()
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ts, pose, q in zip(np.asarray(timestamps, dtype=np.float64), poses_c2w, quat):
        t = pose[:3, 3]
        values = " ".join(f"{v:.12f}" for v in (*t, *q))
        lines.append(f"{format_timestamp(ts)} {values}")
    return "\n".join(lines) + "\n"


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, poses_c2w: np.ndarray) -> None:
    """Write camera-to-world poses as a TUM trajectory (atomically: temporary file, then rename)."""
    write_text_atomic(path, format_tum_trajectory(timestamps, poses_c2w))


@contextmanager
def atomic_write(path: str | Path, mode: str = "w"):
    """``with atomic_write(path) as f: ...``: the file appears under ``path`` only once it is complete (a
    temporary file beside it, flushed, fsynced and renamed). On any failure the temporary file is removed and
    ``path`` keeps what it held; a full disk raises :class:`~rrto_slam.errors.DiskFullError` naming the file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(path) from None
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)


# -- plain timestamped file lists (TUM RGB-D rgb.txt / depth.txt) --------------------------------------------


def read_file_list(path: str | Path) -> list[tuple[float, str]]:
    """``timestamp filename`` lines of a TUM RGB-D list file."""
    path = Path(path)
    out = []
    for lineno, parts in _numeric_rows(path, 2):
        out.append((float(_floats(path, lineno, parts[:1])[0]), parts[1]))
    return out


# -- intrinsics ------------------------------------------------------------------------------------------------


def rgb_to_u8(rgb: np.ndarray) -> np.ndarray:
    """An image in [0, 1] as 8 bits, rounded (the one quantisation every writer and feature detector uses)."""
    return (np.clip(np.asarray(rgb), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def gray_u8(rgb: np.ndarray) -> np.ndarray:
    """An (H, W, 3) RGB frame in [0, 1] as 8-bit grey, for OpenCV's detectors and optical flow."""
    import cv2

    return cv2.cvtColor(rgb_to_u8(rgb), cv2.COLOR_RGB2GRAY)


def write_rgb_image(path: str | Path, rgb: np.ndarray) -> None:
    """An (H, W, 3) RGB frame in [0, 1] as an 8-bit image file (PNG, JPEG: by the suffix)."""
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(rgb_to_u8(rgb), cv2.COLOR_RGB2BGR)):
        raise InputError(f"{path}: could not write the image")


def write_intrinsics(path: str | Path, intr: Intrinsics, distortion: tuple[float, ...] | None = None) -> None:
    """3x3 K, one row per line (the layout of 7-Scenes' camera-intrinsics.txt), then the distortion coefficients
    on one line where there are any (:func:`rrto_slam.camera.read_calibration` reads both)."""
    rows = [" ".join(f"{v:.10g}" for v in row) for row in intr.K]
    if distortion:
        rows.append(" ".join(f"{v:.10g}" for v in distortion))
    write_text_atomic(path, "\n".join(rows) + "\n")


# -- COLMAP models -----------------------------------------------------------------------------------------------

# model id -> (name, number of parameters); the order of COLMAP's src/colmap/sensor/models.h
COLMAP_CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
_MODEL_BY_NAME = {name: (mid, n) for mid, (name, n) in COLMAP_CAMERA_MODELS.items()}
_SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"}


@dataclass
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def intrinsics(self) -> Intrinsics:
        """Pinhole part of the model, converted to the OpenCV pixel-centre convention (distortion dropped)."""
        p = self.params
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if self.model in _SINGLE_FOCAL else (p[0], p[1], p[2], p[3])
        return Intrinsics(float(fx), float(fy), float(cx) - 0.5, float(cy) - 0.5, self.width, self.height)

    def opencv_distortion(self) -> tuple[float, ...] | None:
        """The model's distortion as OpenCV coefficients (k1, k2, p1, p2[, k3, k4, k5, k6]); ``None`` for a pinhole
        and for models OpenCV's radial-tangential model does not cover (fisheye, FOV)."""
        p = [float(v) for v in self.params]
        coeffs = {"SIMPLE_RADIAL": lambda: (p[3], 0.0, 0.0, 0.0), "RADIAL": lambda: (p[3], p[4], 0.0, 0.0),
                  "OPENCV": lambda: tuple(p[4:8]), "FULL_OPENCV": lambda: tuple(p[4:12])}.get(self.model)
        if coeffs is None:
            return None
        vals = coeffs()
        return vals if any(vals) else None

    @property
    def has_distortion(self) -> bool:
        n_pinhole = 3 if self.model in _SINGLE_FOCAL else 4
        return bool(np.any(self.params[n_pinhole:] != 0))


@dataclass
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    world_to_camera: np.ndarray  # (4, 4) float64


@dataclass
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))


def _pose_from_colmap(qvec_wxyz: np.ndarray, tvec: np.ndarray, where: str) -> np.ndarray:
    q = check_quaternion(np.asarray(qvec_wxyz, dtype=np.float64), where)
    pose = np.eye(4)
    pose[:3, :3] = geometry.quat_to_rotmat(torch.from_numpy(np.r_[q[1:4], q[0]])).numpy()
    pose[:3, 3] = tvec
    return pose


def find_colmap_model(root: str | Path) -> Path | None:
    """The folder holding cameras/images files under ``root`` (``sparse/0``, ``sparse`` or ``root``)."""
    root = Path(root)
    for cand in (root / "sparse" / "0", root / "sparse", root):
        for ext in (".bin", ".txt"):
            if (cand / f"cameras{ext}").is_file() and (cand / f"images{ext}").is_file():
                return cand
    return None


def read_colmap_model(model_dir: str | Path) -> ColmapModel:
    """Read a COLMAP sparse model folder, binary (``*.bin``) or text (``*.txt``); points3D is optional."""
    d = Path(model_dir)
    if (d / "cameras.bin").is_file() and (d / "images.bin").is_file():
        model = ColmapModel(_read_cameras_bin(d / "cameras.bin"), _read_images_bin(d / "images.bin"))
        if (d / "points3D.bin").is_file():
            model.points_xyz, model.points_rgb = _read_points_bin(d / "points3D.bin")
    elif (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
        model = ColmapModel(_read_cameras_txt(d / "cameras.txt"), _read_images_txt(d / "images.txt"))
        if (d / "points3D.txt").is_file():
            model.points_xyz, model.points_rgb = _read_points_txt(d / "points3D.txt")
    else:
        raise InputError(f"{d}: no COLMAP model (cameras.bin/images.bin or cameras.txt/images.txt)")
    for img in model.images:
        if img.camera_id not in model.cameras:
            raise InputError(f"{d}: image {img.name!r} refers to camera {img.camera_id}, which is not defined")
    model.images.sort(key=lambda im: natural_key(im.name))
    return model


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for lineno, parts in _numeric_rows(path, 5):
        name = parts[1]
        if name not in _MODEL_BY_NAME:
            raise InputError(f"{path}:{lineno}: unknown camera model {name!r}")
        n = _MODEL_BY_NAME[name][1]
        if len(parts) < 4 + n:
            raise InputError(f"{path}:{lineno}: camera model {name} needs {n} parameters, found {len(parts) - 4}")
        vals = _floats(path, lineno, [parts[0], *parts[2 : 4 + n]])
        cams[int(vals[0])] = ColmapCamera(int(vals[0]), name, int(vals[1]), int(vals[2]), vals[3:])
    return cams


def _read_images_txt(path: Path) -> list[ColmapImage]:
    images = []
    rows = _numeric_rows_keep_empty(path)
    # images.txt alternates a pose line and a 2D-points line (which may be empty).
    i = 0
    while i < len(rows):
        lineno, parts = rows[i]
        if len(parts) < 10:
            raise InputError(f"{path}:{lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        vals = _floats(path, lineno, parts[:9])
        pose = _pose_from_colmap(vals[1:5], vals[5:8], f"{path}:{lineno}")
        images.append(ColmapImage(int(vals[0]), " ".join(parts[9:]), int(vals[8]), pose))
        i += 2
    return images


def _numeric_rows_keep_empty(path: Path) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    return [(n, line.split()) for n, line in enumerate(text.splitlines(), start=1) if not line.startswith("#")]


def _read_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = _numeric_rows(path, 7)
    if not rows:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    vals = np.stack([_floats(path, n, p[1:7]) for n, p in rows])
    return vals[:, :3], vals[:, 3:6].astype(np.uint8)


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.buf = path.read_bytes()
        self.pos = 0

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.buf):
            raise InputError(f"{self.path}: truncated COLMAP binary file")
        out = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += size
        return out

    def read_cstring(self) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise InputError(f"{self.path}: truncated COLMAP binary file")
        s = self.buf[self.pos : end].decode("utf-8")
        self.pos = end + 1
        return s


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    cams = {}
    for _ in range(r.read("Q")[0]):
        cam_id, model_id, w, h = r.read("iiQQ")
        if model_id not in COLMAP_CAMERA_MODELS:
            raise InputError(f"{path}: unknown camera model id {model_id}")
        name, n = COLMAP_CAMERA_MODELS[model_id]
        cams[cam_id] = ColmapCamera(cam_id, name, int(w), int(h), np.array(r.read("d" * n)))
    return cams


def _read_images_bin(path: Path) -> list[ColmapImage]:
    r = _Reader(path)
    images = []
    for _ in range(r.read("Q")[0]):
        vals = r.read("idddddddi")
        name = r.read_cstring()
        n_pts = r.read("Q")[0]
        r.pos += n_pts * struct.calcsize("<ddq")
        pose = _pose_from_colmap(np.array(vals[1:5]), np.array(vals[5:8]), f"{path} image {name!r}")
        images.append(ColmapImage(vals[0], name, vals[8], pose))
    return images


def _read_points_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    r = _Reader(path)
    xyz, rgb = [], []
    for _ in range(r.read("Q")[0]):
        vals = r.read("QdddBBBd")
        xyz.append(vals[1:4])
        rgb.append(vals[4:7])
        track_len = r.read("Q")[0]
        r.pos += track_len * struct.calcsize("<ii")
    return np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3)


def write_colmap_text(model_dir: str | Path, model: ColmapModel) -> None:
    """Write ``cameras.txt``, ``images.txt`` (no 2D points) and ``points3D.txt`` (empty tracks)."""
    d = Path(model_dir)
    d.mkdir(parents=True, exist_ok=True)
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cam in model.cameras.values():
        params = " ".join(f"{p:.10g}" for p in cam.params)
        cam_lines.append(f"{cam.camera_id} {cam.model} {cam.width} {cam.height} {params}")
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for img in model.images:
        q = geometry.rotmat_to_quat(torch.from_numpy(img.world_to_camera[:3, :3].copy())).numpy()
        t = img.world_to_camera[:3, 3]
        img_lines.append(f"{img.image_id} {q[3]:.12g} {q[0]:.12g} {q[1]:.12g} {q[2]:.12g} "
                         f"{t[0]:.12g} {t[1]:.12g} {t[2]:.12g} {img.camera_id} {img.name}")
        img_lines.append("")
    pt_lines = ["# 3D point list with one line of data per point:", "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]"]
    for i, (p, c) in enumerate(zip(model.points_xyz, model.points_rgb), start=1):
        pt_lines.append(f"{i} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {int(c[0])} {int(c[1])} {int(c[2])} 0")
    write_text_atomic(d / "cameras.txt", "\n".join(cam_lines) + "\n")
    write_text_atomic(d / "images.txt", "\n".join(img_lines) + "\n")
    write_text_atomic(d / "points3D.txt", "\n".join(pt_lines) + "\n")


def colmap_camera_from_intrinsics(camera_id: int, intr: Intrinsics) -> ColmapCamera:
    """A PINHOLE camera for ``intr`` (COLMAP's pixel-centre convention)."""
    return ColmapCamera(camera_id, "PINHOLE", intr.width, intr.height,
                        np.array([intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5]))


# -- helpers -----------------------------------------------------------------------------------------------------


def natural_key(name: str) -> list:
    """Sort key under which ``img2`` precedes ``img10``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]



# -- 3DGS PLY ----------------------------------------------------------------------------------------------------


def write_gaussian_ply(path: str | Path, cloud, frames=None) -> None:
    """The standard 3DGS layout (binary little-endian): x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2
    rot_0..3, with ``f_dc = (rgb - 0.5) / SH_C0``, opacity as a logit, log scales, quaternion (w, x, y, z).
    ``frames``: each Gaussian's tracked frame of insertion, one more property ``frame`` (3DGS viewers ignore it;
    ``rrto-slam view`` shows the map as it grew)."""
    from rrto_slam.render.gaussians import SH_C0

    c = cloud.detach().to("cpu")
    n = len(c)
    cols = [c.means.numpy(), np.zeros((n, 3), np.float32), ((c.colors - 0.5) / SH_C0).numpy()]
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    if c.sh_rest is not None:
        # 3DGS orders f_rest channel-major: all coefficients of R, then G, then B
        rest = c.sh_rest.permute(0, 2, 1).reshape(n, -1).numpy()
        cols.append(rest)
        names += [f"f_rest_{i}" for i in range(rest.shape[1])]
    cols += [c.opacity_logits.numpy()[:, None], c.log_scales.numpy(), c.quats.numpy()]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    if frames is not None:
        cols.append(np.asarray(frames).reshape(n, 1))
        names.append("frame")
    data = np.concatenate([np.asarray(a, np.float32).reshape(n, -1) for a in cols], axis=1)
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property float {nm}\n" for nm in names) + "end_header\n"
    with atomic_write(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(data, dtype="<f4").tobytes())


def read_gaussian_ply(path: str | Path):
    """Read a 3DGS PLY (binary little-endian, float properties) back into a GaussianCloud."""
    from rrto_slam.render.gaussians import SH_C0, GaussianCloud

    path = Path(path)
    data, col = _read_ply_vertices(path)
    n = len(data)

    def take(*keys):
        try:
            return torch.from_numpy(data[:, [col[k] for k in keys]].copy())
        except KeyError as exc:
            raise InputError(f"{path}: PLY lacks property {exc.args[0]!r}") from None

    rest_keys = sorted((k for k in col if k.startswith("f_rest_")), key=lambda k: int(k.split("_")[2]))
    sh_rest = take(*rest_keys).reshape(n, 3, -1).permute(0, 2, 1).contiguous() if rest_keys else None
    return GaussianCloud(take("x", "y", "z"), take("rot_0", "rot_1", "rot_2", "rot_3"),
                         take("scale_0", "scale_1", "scale_2"), take("opacity")[:, 0],
                         take("f_dc_0", "f_dc_1", "f_dc_2") * SH_C0 + 0.5, sh_rest)


def read_gaussian_frames(path: str | Path) -> np.ndarray | None:
    """Each Gaussian's frame of insertion (the ``frame`` property rrto-slam writes), ``None`` where absent."""
    data, col = _read_ply_vertices(Path(path))
    return data[:, col["frame"]].astype(np.int64) if "frame" in col else None


def _read_ply_vertices(path: Path) -> tuple[np.ndarray, dict[str, int]]:
    """(N, properties) float32 vertex data of a binary little-endian PLY and each property's column."""
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: only binary little-endian PLY is supported")
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    names = [h.split()[2] for h in header if h.startswith("property float")]
    data = np.frombuffer(raw[end + len(b"end_header\n"):], dtype="<f4")
    if data.size != n * len(names):
        raise InputError(f"{path}: truncated PLY ({data.size} values for {n} x {len(names)})")
    return data.reshape(n, len(names)), {nm: i for i, nm in enumerate(names)}


# -- nerfstudio ---------------------------------------------------------------------------------------------------

_OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_nerfstudio(path: str | Path, intr: Intrinsics, file_paths: list[str], poses_c2w: np.ndarray) -> None:
    """nerfstudio ``transforms.json``: OpenGL camera axes (x right, y up, z back), pixel centres at +0.5."""
    import json

    frames = [{"file_path": fp, "transform_matrix": (np.asarray(p) @ _OPENCV_TO_OPENGL).tolist()}
              for fp, p in zip(file_paths, poses_c2w)]
    doc = {"camera_model": "OPENCV", "fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx + 0.5, "cy": intr.cy + 0.5,
           "w": intr.width, "h": intr.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")


def read_nerfstudio(path: str | Path) -> tuple[Intrinsics, list[str], np.ndarray]:
    """Inverse of :func:`write_nerfstudio`: intrinsics, file paths and camera-to-world poses (OpenCV axes)."""
    import json

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        intr = Intrinsics(float(doc["fl_x"]), float(doc["fl_y"]), float(doc["cx"]) - 0.5, float(doc["cy"]) - 0.5,
                          int(doc["w"]), int(doc["h"]))
        frames = doc["frames"]
        poses = np.array([np.asarray(f["transform_matrix"], dtype=np.float64) @ _OPENCV_TO_OPENGL for f in frames])
        return intr, [f["file_path"] for f in frames], poses.reshape(-1, 4, 4)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a nerfstudio transforms.json ({exc})") from None
