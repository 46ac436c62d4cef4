"""Every file format rrto-slam reads or writes: TUM trajectories, COLMAP models, intrinsics files.

Pose conventions at this boundary:
- TUM files hold camera-to-world poses ``timestamp tx ty tz qx qy qz qw``; functions here take and return
  camera-to-world 4x4 float64 arrays.
- COLMAP models are read and written by pycolmap; they hold world-to-camera poses, returned here as
  world-to-camera 4x4 (named ``world_to_camera``).
- COLMAP puts the centre of the top-left pixel at (0.5, 0.5); rrto-slam (OpenCV) puts it at (0, 0):
  :func:`opencv_principal_point` is the one function that shifts between them.

Malformed files raise :class:`~rrto_slam.errors.InputError` naming the file and line.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
import signal
import struct
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics
from rrto_slam.errors import DiskFullError, InputError
from rrto_slam.images import gray_u8, rgb_to_u8  # noqa: F401 - re-exported (the writers' quantisation)


def _import_pycolmap():
    """pycolmap with the process's SIGTERM handler kept: on import its glog installs a failure-signal handler that
    turns SIGTERM into an abort with a stack trace, and a run stopped by SIGTERM would not say ``interrupted``.
    Imported here once, in the main thread, for every module that uses it."""
    previous = signal.getsignal(signal.SIGTERM)
    import pycolmap as module

    if threading.current_thread() is threading.main_thread() and previous is not None:
        signal.signal(signal.SIGTERM, previous)
    return module


pycolmap = _import_pycolmap()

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
    temporary file beside it, flushed, fsynced and renamed). The temporary file is created, never opened where it
    stands: a new random name in the target folder, ``O_EXCL | O_NOFOLLOW``, so a link planted there is never
    followed; the rename replaces ``path`` itself (a link at ``path`` is replaced, not written through). On any
    failure the temporary file is removed and ``path`` keeps what it held; a full disk raises
    :class:`~rrto_slam.errors.DiskFullError` naming the file."""
    path = Path(path)
    fd, tmp = create_exclusive(path.parent, f".{path.name}.", ".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(path) from None
        raise


def create_exclusive(folder: Path, prefix: str, suffix: str) -> tuple[int, Path]:
    """A new file ``folder/<prefix><random><suffix>`` created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (mode 0666
    less the umask, as ``open`` gives): its descriptor and path."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = Path(folder) / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(folder))


def save_figure(fig, path: str | Path, dpi: int = 120) -> None:
    """A matplotlib figure as a PNG, written as every file is (:func:`atomic_write`: no link at ``path`` followed)."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi, format="png")
    with atomic_write(path, "wb") as f:
        f.write(buffer.getbuffer())


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)


# -- plain timestamped file lists (TUM RGB-D rgb.txt / depth.txt) --------------------------------------------


def read_file_list(path: str | Path) -> list[tuple[float, str]]:
    """``timestamp filename`` lines of a TUM RGB-D list file, sorted by timestamp (as the benchmark's own
    associate.py reads them, whatever their order in the file); a timestamp listed twice is refused with both
    line numbers."""
    path = Path(path)
    rows = sorted(((float(_floats(path, lineno, parts[:1])[0]), lineno, parts[1])
                   for lineno, parts in _numeric_rows(path, 2)), key=lambda r: (r[0], r[1]))
    for (t0, l0, _), (t1, l1, _) in zip(rows, rows[1:]):
        if t0 == t1:
            raise InputError(f"{path}:{l0} and line {l1}: timestamp {t0:.6f} is listed twice; keep one of "
                             "the two lines")
    return [(t, name) for t, _, name in rows]


# -- intrinsics ------------------------------------------------------------------------------------------------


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
#
# pycolmap reads and writes the files (text and binary, COLMAP 3 and 4 layouts, every camera model); the
# dataclasses below are the project's side of the boundary: world-to-camera 4x4 poses and, through
# :func:`opencv_principal_point`, OpenCV pixel centres.


def opencv_principal_point(cx: float, cy: float, *, to_colmap: bool = False) -> tuple[float, float]:
    """COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV (and rrto-slam) at (0, 0): the one place
    the half-pixel shift between the two is made. ``to_colmap`` goes the other way."""
    shift = 0.5 if to_colmap else -0.5
    return float(cx) + shift, float(cy) + shift


def _pycolmap_camera(model: str, width: int, height: int, params) -> pycolmap.Camera:
    try:
        return pycolmap.Camera(model=model, width=int(width), height=int(height), params=np.asarray(params, float))
    except (ValueError, RuntimeError, TypeError) as exc:
        raise InputError(f"COLMAP camera {model} {width}x{height} {list(params)}: {exc}") from None


@dataclass
class ColmapCamera:
    camera_id: int
    model: str  # COLMAP's model name (``PINHOLE``, ``OPENCV``, ...)
    width: int
    height: int
    params: np.ndarray  # COLMAP's parameters, in COLMAP's pixel convention

    def intrinsics(self) -> Intrinsics:
        """Pinhole part of the model in the OpenCV pixel-centre convention (the distortion is
        :meth:`opencv_distortion`)."""
        cam = _pycolmap_camera(self.model, self.width, self.height, self.params)
        cx, cy = opencv_principal_point(cam.principal_point_x, cam.principal_point_y)
        return Intrinsics(float(cam.focal_length_x), float(cam.focal_length_y), cx, cy, self.width, self.height)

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
        cam = _pycolmap_camera(self.model, self.width, self.height, self.params)
        return bool(np.any(np.asarray(self.params)[list(cam.extra_params_idxs())] != 0))

    @classmethod
    def pinhole(cls, camera_id: int, intr: Intrinsics) -> ColmapCamera:
        """A PINHOLE camera for ``intr``."""
        cx, cy = opencv_principal_point(intr.cx, intr.cy, to_colmap=True)
        return cls(camera_id, "PINHOLE", intr.width, intr.height, np.array([intr.fx, intr.fy, cx, cy]))


@dataclass
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    world_to_camera: np.ndarray  # (4, 4) float64


@dataclass
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]  # the posed images, in natural name order
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))


def find_colmap_model(root: str | Path) -> Path | None:
    """The folder holding cameras/images files under ``root`` (``sparse/0``, ``sparse`` or ``root``)."""
    root = Path(root)
    for cand in (root / "sparse" / "0", root / "sparse", root):
        for ext in (".bin", ".txt"):
            if (cand / f"cameras{ext}").is_file() and (cand / f"images{ext}").is_file():
                return cand
    return None


def read_colmap_model(model_dir: str | Path) -> ColmapModel:
    """Read a COLMAP sparse model folder, binary (``*.bin``) or text (``*.txt``), through pycolmap. Images without
    a pose are left out; quaternions obey the rule of every pose file (:func:`check_quaternion`)."""
    d = Path(model_dir)
    if find_colmap_model(d) != d:
        raise InputError(f"{d}: no COLMAP model (cameras.bin/images.bin or cameras.txt/images.txt)")
    binary = (d / "cameras.bin").is_file() and (d / "images.bin").is_file()
    ext = ".bin" if binary else ".txt"
    if binary:
        _check_binary_lengths(d)
    else:
        _check_images_txt(d / "images.txt", d / "cameras.txt")
    rec = pycolmap.Reconstruction()
    with tempfile.TemporaryDirectory(prefix="rrto-colmap-") as stage:
        src = d
        if not (d / f"points3D{ext}").is_file():  # optional here, required by pycolmap: stage an empty one
            src = Path(stage)
            for f in d.glob(f"*{ext}"):
                (src / f.name).symlink_to(f.resolve())
            (src / f"points3D{ext}").write_bytes(b"\0" * 8 if binary else b"")
        try:
            (rec.read_binary if binary else rec.read_text)(src)
        except (ValueError, RuntimeError, IndexError, MemoryError) as exc:
            what = "a binary file is truncated or corrupt" if binary else "a malformed file"
            raise InputError(f"{d}: COLMAP could not read the model: {what} ({_first_line(exc)})") from None
    cameras = {int(cid): ColmapCamera(int(cid), cam.model.name, int(cam.width), int(cam.height),
                                      np.array(cam.params, dtype=np.float64))
               for cid, cam in rec.cameras.items()}
    images = []
    for img in rec.images.values():
        if not img.has_pose:
            continue
        rigid = img.cam_from_world()
        xyzw = np.asarray(rigid.rotation.quat, dtype=np.float64)
        where = f"{d / ('images' + ext)} image {img.name!r}"
        if not np.all(np.isfinite(rigid.translation)):
            raise InputError(f"{where}: NaN or infinite value")
        q = check_quaternion(xyzw, where)
        pose = np.eye(4)
        pose[:3, :3] = geometry.quat_to_rotmat(torch.from_numpy(q)).numpy()
        pose[:3, 3] = rigid.translation
        images.append(ColmapImage(int(img.image_id), img.name, int(img.camera_id), pose))
    images.sort(key=lambda im: natural_key(im.name))
    points = [rec.points3D[pid] for pid in sorted(rec.points3D.keys())]  # in the order of their ids
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
    return ColmapModel(cameras, images, xyz, rgb)


def _check_images_txt(path: Path, cameras: Path) -> None:
    """A text model's pose lines checked field by field, so that a malformed one is reported with its number
    (COLMAP's reader names only the field). ``images.txt`` alternates a pose line and a 2D-points line (which may
    be empty); only the pose lines are split."""
    camera_ids = {parts[0] for _, parts in _numeric_rows(cameras, 1)}
    try:
        lines = [(n, line) for n, line in enumerate(path.read_text().splitlines(), start=1)
                 if not line.startswith("#")]
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    for lineno, line in lines[::2]:
        parts = line.split()
        if len(parts) < 10:
            raise InputError(f"{path}:{lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        vals = _floats(path, lineno, parts[:9])
        check_quaternion(vals[1:5], f"{path}:{lineno}")
        if parts[8] not in camera_ids:
            raise InputError(f"{path}:{lineno}: image {' '.join(parts[9:])!r} refers to camera {parts[8]}, which "
                             f"{cameras.name} does not define")


class _Cursor:
    """Walks a COLMAP binary file's records by their declared lengths (nothing is kept)."""

    def __init__(self, path: Path):
        self.path, self.buf, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str) -> tuple:
        return struct.unpack_from("<" + fmt, self.buf, self._advance(struct.calcsize("<" + fmt)))

    def skip(self, count: int, fmt: str) -> None:
        self._advance(count * struct.calcsize("<" + fmt))  # a corrupt count of any size ends here, not in struct

    def _advance(self, size: int) -> int:
        if self.pos + size > len(self.buf):
            raise InputError(f"{self.path}: truncated COLMAP binary file (a record runs past byte {len(self.buf)})")
        start, self.pos = self.pos, self.pos + size
        return start

    def cstring(self) -> None:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise InputError(f"{self.path}: truncated COLMAP binary file (an image name has no end)")
        self.pos = end + 1


def _check_binary_lengths(d: Path) -> None:
    """Each binary file's records fit in the file. COLMAP's reader does not check: on a truncated images.bin it
    loops forever reading an image name past the end, on a truncated cameras.bin it returns zero parameters."""
    def records(name: str):
        f = d / name
        if f.is_file():
            cur = _Cursor(f)
            for _ in range(cur.take("Q")[0]):
                yield cur

    for cur in records("rigs.bin"):
        _, n_sensors = cur.take("II")
        if n_sensors:
            cur.take("iI")
        for _ in range(max(n_sensors - 1, 0)):
            if cur.take("iIB")[2]:
                cur.skip(7, "d")
    for cur in records("cameras.bin"):
        _, model_id, _, _ = cur.take("IiQQ")
        try:
            n_params = len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)
        except (ValueError, RuntimeError, TypeError):
            raise InputError(f"{cur.path}: unknown camera model id {model_id}") from None
        cur.skip(n_params, "d")
    for cur in records("frames.bin"):
        cur.take("II7d")
        cur.skip(cur.take("I")[0], "iIQ")
    for cur in records("images.bin"):
        cur.take("I7dI")
        cur.cstring()
        cur.skip(cur.take("Q")[0], "ddQ")
    for cur in records("points3D.bin"):
        cur.take("Q3d3Bd")
        cur.skip(cur.take("Q")[0], "II")


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def write_colmap_model(model_dir: str | Path, model: ColmapModel, *, binary: bool = False) -> None:
    """Write ``model`` through pycolmap as text (``cameras.txt``, ``images.txt`` with no 2D points,
    ``points3D.txt`` with empty tracks; plus COLMAP 4's ``rigs`` and ``frames``) or binary. Each file appears
    complete or not at all: pycolmap writes into a temporary folder inside ``model_dir``, the files are read back
    and renamed into place; a full disk raises :class:`~rrto_slam.errors.DiskFullError`."""
    d = Path(model_dir)
    d.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    for cam in model.cameras.values():
        pc = _pycolmap_camera(cam.model, cam.width, cam.height, cam.params)
        pc.camera_id = cam.camera_id
        rec.add_camera_with_trivial_rig(pc)
    for img in model.images:
        w2c = np.asarray(img.world_to_camera, dtype=np.float64)
        rotation = pycolmap.Rotation3d(geometry.rotmat_to_quat(torch.from_numpy(w2c[:3, :3].copy())).numpy())
        image = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(rotation, w2c[:3, 3]))
    for xyz, rgb in zip(model.points_xyz, model.points_rgb):
        rec.add_point3D(np.asarray(xyz, np.float64), pycolmap.Track(), np.asarray(rgb, np.uint8))
    tmp = Path(tempfile.mkdtemp(prefix=".colmap-", dir=d))
    try:
        try:
            (rec.write_binary if binary else rec.write_text)(tmp)
            if binary:
                _check_binary_lengths(tmp)  # a cut file would make pycolmap's reader loop forever
            back = pycolmap.Reconstruction(tmp)  # COLMAP's writer does not check its streams: read the files back
            complete = (back.num_images(), back.num_points3D()) == (rec.num_images(), rec.num_points3D())
        except (ValueError, RuntimeError, IndexError, InputError) as exc:
            complete, reason = False, _first_line(exc)
        else:
            reason = "the files read back incomplete"
        if not complete:
            if shutil.disk_usage(d).free < 1 << 20:
                raise DiskFullError(d)
            raise OSError(f"{d}: pycolmap could not write the model ({reason})")
        for f in sorted(tmp.iterdir()):
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(f, d / f.name)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(d) from None
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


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
