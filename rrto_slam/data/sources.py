"""Frame sources: video files, image folders, TUM RGB-D, 7-Scenes and COLMAP layouts.

Every source yields :class:`Frame` records lazily, after ``stride`` and ``max_frames`` are applied and the
images are resized to the tracking resolution (intrinsics scaled with them). :func:`open_source` picks the
source from what the path holds.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from rrto_slam import geometry
from rrto_slam.camera import Intrinsics, Undistortion, check_distortion, read_calibration, remap_frame
from rrto_slam.data.registration import SEVEN_SCENES_TRANSLATION, DepthRegistration, seven_scenes_colour
from rrto_slam.data.rolling_shutter import OMEGA_WIDTH, check_readout, measure_angular_velocity, rectify_maps
from rrto_slam.errors import InputError
from rrto_slam.file_interface import (
    find_colmap_model,
    natural_key,
    read_colmap_model,
    read_file_list,
    read_tum_trajectory,
)
from rrto_slam.trajectory import associate

log = logging.getLogger(__name__)

INVALID_DEPTH = 0.0
"""Depth value of pixels without a measurement (depth maps are z-depth in metres, float32)."""

VIDEO_EXTENSIONS = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm"}
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
DEFAULT_FOV_DEG = 79.0  # CF-3DGS's guess for custom data without calibration
MAX_ORTHONORMALITY_ERROR = 1e-2  # reference rotations further from SO(3) than this are rejected
REPAIR_WARN_ERROR = 1e-6  # re-orthonormalising a rotation further than this from SO(3) is reported (once)
_warned_repairs: set[str] = set()

# Calibrations of the TUM RGB-D benchmark's three Kinects (colour camera, 640x480).
KINECT_READOUT = 0.025  # s; fr1_rpy dev is tracked best with 20-30 ms of readout
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
# the benchmark's published distortion (d0..d4 = k1, k2, p1, p2, k3); freiburg3's images are already undistorted
TUM_DISTORTION = {
    "freiburg1": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "freiburg2": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
}


@dataclass
class Frame:
    """One frame of a sequence.

    Attributes:
        index: position in the source sequence before stride (frame number of a video, line of rgb.txt).
        timestamp: seconds (the source's own; ``index / fps`` where it has none).
        rgb: (H, W, 3) float32 in [0, 1].
        depth: (H, W) float32 z-depth in metres, ``INVALID_DEPTH`` (0) where unmeasured; None without depth.
        pose_c2w: (4, 4) float64 reference camera-to-world pose, or None.
        name: the frame's file (its colour image, or the video and frame number), for messages.
        depth_name: the depth image's file, where the frame has one.
        turn_rate: the camera's angular speed (degrees a second) the frame was rectified for with a rolling
            shutter (:mod:`~rrto_slam.data.rolling_shutter`); None without.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray | None = None
    pose_c2w: np.ndarray | None = None
    name: str = ""
    depth_name: str | None = None
    turn_rate: float | None = None


def parse_resolution(text: str) -> tuple[int, int]:
    """``"160x120"`` -> (160, 120)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise InputError(f"resolution must look like 160x120, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def check_pose(pose: np.ndarray, where: str) -> np.ndarray:
    """Validate a reference camera-to-world pose and re-orthonormalise its rotation (returns a copy)."""
    pose = np.array(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{where}: a pose must be 4x4, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise InputError(f"{where}: pose holds NaN or infinite values")
    if np.abs(pose[3] - (0, 0, 0, 1)).max() > 1e-6:
        row = " ".join(f"{v:g}" for v in pose[3])
        raise InputError(f"{where}: the last row of a pose must be 0 0 0 1, found {row}")
    rot = torch.from_numpy(pose[:3, :3].copy())
    err = float(geometry.orthonormality_error(rot))
    det = float(np.linalg.det(pose[:3, :3]))
    if det < 0 and err <= MAX_ORTHONORMALITY_ERROR:
        raise InputError(f"{where}: the rotation is a reflection (det R = {det:.3g}), not a rotation; the pose is "
                         "mirrored (a left-handed frame)")
    if err > MAX_ORTHONORMALITY_ERROR or det <= 0:
        raise InputError(f"{where}: rotation is not a rotation (|R^T R - I| = {err:.3g})")
    if err > REPAIR_WARN_ERROR:
        group = str(Path(where.split(":")[0]).parent)
        if group not in _warned_repairs:
            _warned_repairs.add(group)
            log.warning("%s: reference rotations are orthonormal only to ~%.1g; re-orthonormalised (reported once "
                        "per folder)", where, err)
    pose[:3, :3] = geometry.orthonormalize(rot).numpy()
    pose[3] = (0, 0, 0, 1)
    return pose


class FrameSource:
    """Base class: subclasses list their native frames; this class applies stride, max_frames and resizing.

    Subclasses set ``self._native_size`` (W, H), ``self._timestamps`` and the camera (:meth:`_set_camera`), and
    implement ``_load(i) -> (rgb uint8 (H, W, 3) RGB, depth float32 metres or None)`` for native index ``i``;
    they may override ``_pose(i)``.

    Lens distortion: where the calibration has it (``distortion``, else the calibration the intrinsics came from:
    an intrinsics file's distortion line, the TUM benchmark's published coefficients, a COLMAP camera), every
    frame is undistorted once at native size onto the pinhole camera :class:`~rrto_slam.camera.Undistortion`
    picks; ``intrinsics`` is then that pinhole camera and ``input_intrinsics`` the camera the frames came from.
    """

    kind = "frames"
    has_depth = False
    has_poses = False
    registration = None  # a DepthRegistration where the source registers its depth to the colour camera
    intrinsics_guessed = False  # True where no calibration was given or found (a field-of-view guess)
    camera_note: dict | None = None  # where an uncalibrated camera's intrinsics came from (rrto_slam.api.open_input)
    choices = None  # what `track` chose where no option said (rrto_slam.choices.InputChoices), or None
    known_readout: float | None = None  # the rolling-shutter readout (s) measured for the source's camera, if any

    def __init__(
        self,
        path: str | Path,
        *,
        stride: int = 1,
        max_frames: int | None = None,
        resolution: tuple[int, int] | None = None,
        intrinsics: Intrinsics | None = None,
        distortion: tuple[float, ...] | list[float] | None = None,
        rolling_shutter: float | None = None,
    ) -> None:
        if stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise InputError(f"max-frames must be >= 1, got {max_frames}")
        self.path = Path(path)
        self.stride = stride
        self.max_frames = max_frames
        self._requested_resolution = resolution
        self._intrinsics_override = intrinsics
        # None: not given (the calibration's own applies); () or zeros: given as none
        self._distortion_given = distortion is not None
        self._distortion_override = check_distortion(distortion) if distortion else None
        self._native_distortion: tuple[float, ...] | None = None
        self.readout = check_readout(rolling_shutter)
        self._loaded: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}  # the last few native frames read
        self._rate_failures = 0

    def _finish_init(self) -> None:
        """Called by subclasses once the native size, intrinsics and timestamps are known."""
        w0, h0 = self._native_size
        if self._requested_resolution is None:
            self.resolution = (w0, h0)
        else:
            w, h = self._requested_resolution
            if w > w0 or h > h0:
                raise InputError(f"{self.path}: --resolution {w}x{h} is larger than the source's {w0}x{h0}")
            self.resolution = (w, h)
        native = self._intrinsics_override
        if native is not None and (native.width, native.height) != (w0, h0):
            # intrinsics given at the tracking resolution: bring them to native size for a single convention
            native = native.scaled(w0, h0)
        self.input_intrinsics = native or self._native_intrinsics
        if self._distortion_given:
            dist = self._distortion_override
        else:  # given intrinsics replace the calibration, its distortion too
            dist = None if native is not None else self._native_distortion
        self.undistortion = Undistortion(self.input_intrinsics, dist) if dist else None
        self.native_intrinsics = self.undistortion.camera if self.undistortion else self.input_intrinsics
        self.intrinsics = self.native_intrinsics.scaled(*self.resolution)
        n = len(self._timestamps)
        self._indices = list(range(0, n, self.stride))[: self.max_frames]

    # -- public --------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._indices)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self)):
            yield self[k]

    def __getitem__(self, k: int) -> Frame:
        i = self._indices[k]
        omega = self.angular_velocity(i) if self.readout else None  # reads the native frames beside i, in order
        rgb, depth = self._resize(*(self._load_cached(i) if self.readout else self._load(i)), i, omega)
        turn_rate = None if omega is None else float(np.degrees(np.linalg.norm(omega)))
        depth_file = self._depth_file(i) if depth is not None else None
        return Frame(i, float(self._timestamps[i]), rgb, depth, self._pose(i), self._frame_name(i),
                     str(depth_file) if depth_file is not None else None, turn_rate)

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray([self._timestamps[i] for i in self._indices], dtype=np.float64)

    def source_index(self, k: int) -> int:
        """The source's own frame number of the k-th selected frame (after stride and max_frames)."""
        return self._indices[k]

    def reference_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (M,) and camera-to-world reference poses (M, 4, 4) of the selected frames that have one,
        read without loading any image."""
        refs = self.frame_references()
        ts = [float(self._timestamps[i]) for i, p in zip(self._indices, refs) if p is not None]
        poses = [p for p in refs if p is not None]
        return np.asarray(ts, dtype=np.float64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)

    def frame_references(self) -> list[np.ndarray | None]:
        """One camera-to-world reference pose per selected frame, ``None`` where the frame has none (a gap in a
        motion capture), read without loading any image."""
        return [self._pose(i) for i in self._indices]

    def options(self) -> dict:
        """Keyword arguments, beyond stride / max_frames / resolution / intrinsics, that reopen this source as it is."""
        return {}

    def at_width(self, width: int | None = None) -> FrameSource:
        """The same frames (stride, frame cap, undistortion) at native size, or ``width`` pixels wide."""
        w0, h0 = self.native_intrinsics.width, self.native_intrinsics.height
        if width is None or width == w0:
            size = (w0, h0)
        elif width < 16:
            raise InputError(f"width {width}: at least 16 pixels")
        else:
            size = (int(width), max(1, round(h0 * width / w0)))
        return type(self)(self.path, stride=self.stride, max_frames=self.max_frames, resolution=size,
                          intrinsics=self.input_intrinsics, distortion=self.distortion or (),
                          rolling_shutter=self.readout, **self.options())

    def check_frames(self) -> None:
        """Every selected frame's files, checked from their headers and last bytes before a run starts: colour
        present, readable, complete and of the sequence's size; depth (where the source has it) present, 16-bit,
        one channel and of the colour's size; with a rolling shutter, the native frames beside each one too (its
        turn is measured from them). Raises :class:`InputError` naming the file."""
        for i in self._frames_read():
            colour = self._colour_file(i)
            if colour is not None:
                size, _ = _image_header(colour)
                if size != self._native_size:
                    w0, h0 = self._native_size
                    raise InputError(f"{colour}: image is {size[0]}x{size[1]}, the sequence's first is {w0}x{h0}")
            depth = self._depth_file(i)
            if depth is not None:
                _check_depth_header(depth, self._native_size)

    def _frames_read(self) -> list[int]:
        """The native frames a pass over the source reads: the selected ones, and with a rolling shutter the frames
        just before and after each."""
        if not self.readout:
            return list(self._indices)
        n = len(self._timestamps)
        return sorted({j for i in self._indices for j in (max(i - 1, 0), i, min(i + 1, n - 1))})

    def _colour_file(self, i: int) -> Path | None:
        """The colour image file of native frame ``i`` (None: the source is not one file per frame)."""
        return None

    def _depth_file(self, i: int) -> Path | None:
        """The depth image file of native frame ``i``, where it has one."""
        return None

    def describe(self) -> str:
        w, h = self.resolution
        return f"{self.kind} {self.path} ({len(self)} frames at {w}x{h}, depth: {'yes' if self.has_depth else 'no'})"

    @property
    def distortion(self) -> tuple[float, ...] | None:
        """The distortion coefficients the frames are undistorted with (OpenCV order), ``None`` for none."""
        return self.undistortion.coeffs if self.undistortion else None

    # -- for subclasses --------------------------------------------------------------------------------------
    def _set_camera(self, *found: tuple[Intrinsics, tuple[float, ...] | None] | None, guess=None) -> None:
        """The native camera: the given intrinsics, else the first calibration ``(intrinsics, distortion)`` found,
        else ``guess()`` (a field-of-view guess, which warns; ``intrinsics_guessed`` says so)."""
        self.intrinsics_guessed = False
        if self._intrinsics_override is not None:
            self._native_intrinsics = self._intrinsics_override
            return
        for calib in found:
            if calib is not None:
                self._native_intrinsics, self._native_distortion = calib
                return
        self._native_intrinsics = guess()
        self.intrinsics_guessed = True

    def _pose(self, i: int) -> np.ndarray | None:
        return None

    def angular_velocity(self, i: int) -> np.ndarray:
        """The camera's angular velocity (3,), body frame, radians per second, at native frame ``i``: the turn from
        the native frame before to the one after (:mod:`~rrto_slam.data.rolling_shutter`); zero where it cannot
        be measured (a single frame; too few corners agree), which leaves that frame as it was read."""
        n = len(self._timestamps)
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        if a == b:
            return np.zeros(3)
        grey_a = self._grey(a)
        self._load_cached(i)  # a, i, b in order: a video decodes forwards
        w0, h0 = self._native_size
        small = self.input_intrinsics.scaled(*grey_a.shape[::-1]) if grey_a.shape != (h0, w0) else \
            self.input_intrinsics
        depth_a = self._load_cached(a)[1]
        if depth_a is not None and depth_a.shape != grey_a.shape:
            depth_a = cv2.resize(depth_a, grey_a.shape[::-1], interpolation=cv2.INTER_NEAREST)
        dt = float(self._timestamps[b] - self._timestamps[a])
        omega = measure_angular_velocity(grey_a, self._grey(b), small, self.distortion, dt, self.readout, depth_a)
        if omega is None:
            self._rate_failures += 1
            if self._rate_failures == 1:
                log.warning("%s: too few corners agree on the camera's turn at frame %d; it is not rectified for "
                            "the rolling shutter (reported once)", self.path, i)
            return np.zeros(3)
        return omega

    def _load_cached(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``_load(i)``, kept for the next calls: a rolling-shutter source reads each frame's neighbours, which at
        stride 1 are the frames it reads next (and a video decodes forwards)."""
        if i not in self._loaded:
            self._loaded[i] = self._load(i)
            while len(self._loaded) > 3:
                self._loaded.pop(next(iter(self._loaded)))  # the first read
        return self._loaded[i]

    def _grey(self, i: int) -> np.ndarray:
        """Native frame ``i`` in grey, at most ``OMEGA_WIDTH`` pixels wide (what its turn is measured on)."""
        rgb = self._load_cached(i)[0]
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        w0, h0 = self._native_size
        if w0 > OMEGA_WIDTH:
            grey = cv2.resize(grey, (OMEGA_WIDTH, round(h0 * OMEGA_WIDTH / w0)), interpolation=cv2.INTER_AREA)
        return grey

    def _resize(self, rgb: np.ndarray, depth: np.ndarray | None, i: int,
                omega: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Native frame ``i`` as tracked: checked, undistorted (and with ``omega``, the angular velocity it was read
        at, rectified for the rolling shutter, in the same resampling), at the tracking resolution."""
        w0, h0 = self._native_size
        if rgb.shape[:2] != (h0, w0):
            raise InputError(
                f"{self._frame_name(i)}: image is {rgb.shape[1]}x{rgb.shape[0]}, the sequence's first is {w0}x{h0}"
            )
        if depth is not None and depth.shape != rgb.shape[:2]:
            where = self._depth_file(i) or self._frame_name(i)
            raise InputError(f"{where}: depth is {depth.shape[1]}x{depth.shape[0]} but colour is {w0}x{h0}")
        if omega is not None:
            mx, my, z_factor = rectify_maps(self.input_intrinsics, self.distortion, self.native_intrinsics, omega,
                                            self.readout)
            rgb, depth = remap_frame(rgb, depth, (mx, my))
            depth = None if depth is None else depth * z_factor
        elif self.undistortion is not None:
            rgb, depth = self.undistortion.apply(rgb, depth)
        w, h = self.resolution
        if (w, h) != (w0, h0):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            if depth is not None:
                # nearest keeps invalid pixels invalid instead of blending them with their neighbours
                depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        out = rgb.astype(np.float32) / 255.0
        return out, None if depth is None else depth.astype(np.float32)

    def _frame_name(self, i: int) -> str:
        return f"{self.path} frame {i}"


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_depth_png(path: Path, scale: float, invalid_raw: tuple[int, ...] = (0,)) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"{path}: not a readable depth image")
    if raw.ndim != 2:
        raise InputError(f"{path}: depth image must have one channel, found {raw.shape[2]}")
    depth = raw.astype(np.float32) / scale
    for v in invalid_raw:
        depth[raw == v] = INVALID_DEPTH
    return depth


_TRAILERS = {".png": (b"IEND\xaeB`\x82",), ".jpg": (b"\xff\xd9",), ".jpeg": (b"\xff\xd9",)}
_SIXTEEN_BIT = ("I;16", "I;16B", "I;16L", "I;16N")


def _image_header(path: Path) -> tuple[tuple[int, int], str]:
    """``((width, height), Pillow mode)`` of an image file read from its header, after checking that the file is
    there and ends as a complete PNG / JPEG does (a truncated file decodes with a warning and grey rows)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise InputError(f"{path}: image file missing")
    try:
        with Image.open(path) as im:
            size, mode = im.size, im.mode
    except (OSError, UnidentifiedImageError, ValueError):
        raise InputError(f"{path}: not a readable image") from None
    trailers = _TRAILERS.get(path.suffix.lower())
    if trailers:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 64))
            tail = f.read().rstrip(b"\0\r\n ")
        if not tail.endswith(trailers):
            raise InputError(f"{path}: the image is truncated (the file ends before its last "
                             f"{'chunk' if path.suffix.lower() == '.png' else 'marker'})")
    return size, mode


def _check_depth_header(path: Path, colour_size: tuple[int, int]) -> None:
    size, mode = _image_header(path)
    if mode not in _SIXTEEN_BIT:
        raise InputError(f"{path}: depth must be a 16-bit single-channel PNG, this image is {mode} "
                         f"({'8-bit' if mode in ('L', 'P', 'RGB', 'RGBA') else 'another format'})")
    if size != colour_size:
        raise InputError(f"{path}: depth is {size[0]}x{size[1]} but colour is {colour_size[0]}x{colour_size[1]}")


def _image_size(path: Path) -> tuple[int, int]:
    img = _read_image(path)
    return img.shape[1], img.shape[0]


def _check_same_size(files: list[Path], size: tuple[int, int]) -> None:
    """Every image of a folder has the first one's size; read from the file headers only (Pillow), not decoded."""
    for f in files[1:]:
        other, _ = _image_header(f)
        if other != size:
            raise InputError(f"{f}: image is {other[0]}x{other[1]}, the folder's first ({files[0].name}) is "
                             f"{size[0]}x{size[1]}; a sequence needs one image size")


def _folder_calibration(folder: Path, size: tuple[int, int],
                        names: tuple[str, ...]) -> tuple[Intrinsics, tuple[float, ...] | None] | None:
    """``(intrinsics, distortion)`` from the first of ``names`` in ``folder`` (:func:`read_calibration`)."""
    for name in names:
        if (folder / name).is_file():
            return read_calibration(folder / name, *size)
    return None


def _fov_guess(path: Path, size: tuple[int, int]) -> Intrinsics:
    log.warning(
        "%s: no intrinsics given or found; guessing a %.0f degree horizontal field of view "
        "(pass --intrinsics fx,fy,cx,cy or --intrinsics-file for a calibrated camera)", path, DEFAULT_FOV_DEG
    )
    return Intrinsics.from_fov(*size, fov_deg=DEFAULT_FOV_DEG)


class VideoSource(FrameSource):
    """A video file read with OpenCV (mp4, avi, mkv, mov, ...). Timestamps are ``frame / fps``.

    Intrinsics: the argument, else ``<video stem>.intrinsics.txt`` beside the file, else a field-of-view guess.
    """

    kind = "video"

    def __init__(self, path: str | Path, *, fps: float | None = None, **kw) -> None:
        super().__init__(path, **kw)
        if not self.path.is_file():
            raise InputError(f"{self.path}: video file not found")
        cap = cv2.VideoCapture(str(self.path))
        ok, first = cap.read() if cap.isOpened() else (False, None)
        if not ok or first is None:
            cap.release()
            raise InputError(f"{self.path}: not a readable video (OpenCV could not decode a frame)")
        rate = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        if count <= 0:
            count = self._count_frames()
        self.fps = float(rate)
        self._native_size = (first.shape[1], first.shape[0])
        self._set_camera(_folder_calibration(self.path.parent, self._native_size,
                                             (f"{self.path.stem}.intrinsics.txt",)),
                         guess=lambda: _fov_guess(self.path, self._native_size))
        self._timestamps = np.arange(count) / self.fps
        self._cap: cv2.VideoCapture | None = None
        self._next = 0
        self._finish_init()

    def check_frames(self) -> None:
        """Decode the first and the last frame a pass reads: a video whose header is intact may not decode to the
        end."""
        read = self._frames_read()
        for i in (read[0], read[-1]):
            try:
                self._load(i)
            except InputError:
                n = self._count_frames()
                raise InputError(f"{self.path}: frame {i} does not decode (the header says {len(self._timestamps)} "
                                 f"frames, {n} decode); pass --max-frames {len(range(0, n, self.stride))} or "
                                 "repair the file") from None
        self._cap.release()
        self._cap = None

    def _count_frames(self) -> int:
        cap = cv2.VideoCapture(str(self.path))
        n = 0
        while cap.grab():
            n += 1
        cap.release()
        return n

    def _load(self, i: int) -> tuple[np.ndarray, None]:
        # Sequential reads are the common case; seek only when the caller jumps backwards or far ahead.
        if self._cap is None or i < self._next or i - self._next > 2 * self.stride + 30:
            if self._cap is not None:
                self._cap.release()
            self._cap = cv2.VideoCapture(str(self.path))
            if i > 0:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            self._next = int(self._cap.get(cv2.CAP_PROP_POS_FRAMES))
        while self._next < i:
            if not self._cap.grab():
                break
            self._next += 1
        ok, img = self._cap.read()
        if not ok or img is None:
            raise InputError(f"{self.path}: could not decode frame {i} (truncated or corrupt video?)")
        self._next = i + 1
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), None

    def __del__(self) -> None:
        if getattr(self, "_cap", None) is not None:
            self._cap.release()


class ImageFolderSource(FrameSource):
    """A folder of images in natural sort order, all of one size; optional ``intrinsics.txt`` beside them."""

    kind = "image folder"

    def __init__(self, path: str | Path, *, fps: float = 30.0, **kw) -> None:
        super().__init__(path, **kw)
        folder = self.path / "images" if (self.path / "images").is_dir() else self.path
        self._files = sorted(
            (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
            key=lambda p: natural_key(p.name),
        )
        if not self._files:
            raise InputError(f"{self.path}: no images found ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        self._native_size = _image_size(self._files[0])
        _check_same_size(self._files, self._native_size)
        self._set_camera(_folder_calibration(self.path, self._native_size, ("intrinsics.txt", "camera-intrinsics.txt")),
                         guess=lambda: _fov_guess(self.path, self._native_size))
        self._timestamps = np.arange(len(self._files)) / fps
        self._finish_init()

    def _load(self, i: int) -> tuple[np.ndarray, None]:
        return _read_image(self._files[i]), None

    def _colour_file(self, i: int) -> Path:
        return self._files[i]

    def _frame_name(self, i: int) -> str:
        return str(self._files[i])


class TumRgbdSource(FrameSource):
    """TUM RGB-D layout: rgb.txt, depth.txt (16-bit PNG, factor 5000), optional groundtruth.txt.

    Depth and ground truth are associated to each colour frame by nearest timestamp within
    ``max_difference`` seconds (0.02, as the benchmark's associate.py). Intrinsics come from the argument,
    ``intrinsics.txt`` in the folder, the benchmark's calibration when the folder name says freiburg1/2/3,
    or a field-of-view guess, in that order.
    """

    kind = "TUM RGB-D"
    DEPTH_FACTOR = 5000.0

    def __init__(self, path: str | Path, *, max_difference: float = 0.02, **kw) -> None:
        super().__init__(path, **kw)
        rgb_list = read_file_list(self.path / "rgb.txt")
        if not rgb_list:
            raise InputError(f"{self.path / 'rgb.txt'}: lists no images")
        self._rgb_ts = np.array([t for t, _ in rgb_list])
        self._rgb_files = [self.path / f for _, f in rgb_list]
        self._depth_files: list[Path | None] = [None] * len(rgb_list)
        if (self.path / "depth.txt").is_file():
            depth_list = read_file_list(self.path / "depth.txt")
            match = associate(self._rgb_ts, np.array([t for t, _ in depth_list]), max_difference)
            self._depth_files = [self.path / depth_list[j][1] if j >= 0 else None for j in match]
            self.has_depth = any(f is not None for f in self._depth_files)
        self._gt: list[np.ndarray | None] = [None] * len(rgb_list)
        if (self.path / "groundtruth.txt").is_file():
            gt_ts, gt_poses = read_tum_trajectory(self.path / "groundtruth.txt")
            match = associate(self._rgb_ts, gt_ts, max_difference)
            where = str(self.path / "groundtruth.txt")
            self._gt = [check_pose(gt_poses[j], where) if j >= 0 else None for j in match]
            self.has_poses = any(p is not None for p in self._gt)
        self._native_size = _image_size(self._rgb_files[0])
        self._set_camera(_folder_calibration(self.path, self._native_size, ("intrinsics.txt",)),
                         self._benchmark_calibration(), guess=lambda: _fov_guess(self.path, self._native_size))
        if self._benchmark_camera() is not None:
            self.known_readout = KINECT_READOUT  # the benchmark's Kinect and Xtion cameras have rolling shutters
        self._timestamps = self._rgb_ts
        self._finish_init()

    def _benchmark_calibration(self) -> tuple[Intrinsics, tuple[float, ...] | None] | None:
        """The benchmark's published camera where the folder name says freiburg1/2/3."""
        key = self._benchmark_camera()
        if key is None:
            return None
        return Intrinsics(*TUM_INTRINSICS[key], 640, 480).scaled(*self._native_size), TUM_DISTORTION.get(key)

    def _benchmark_camera(self) -> str | None:
        """``freiburg1/2/3`` where the folder name says which of the benchmark's cameras took it."""
        return next((key for key in TUM_INTRINSICS if key in self.path.resolve().name), None)

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        rgb = _read_image(self._rgb_files[i])
        f = self._depth_files[i]
        depth = _read_depth_png(f, self.DEPTH_FACTOR) if f is not None else None
        if depth is None and self.has_depth:
            depth = np.full(rgb.shape[:2], INVALID_DEPTH, np.float32)  # frame without associated depth
        return rgb, depth

    def _pose(self, i: int) -> np.ndarray | None:
        return self._gt[i]

    def _colour_file(self, i: int) -> Path:
        return self._rgb_files[i]

    def _depth_file(self, i: int) -> Path | None:
        return self._depth_files[i]

    def _frame_name(self, i: int) -> str:
        return str(self._rgb_files[i])


class SevenScenesSource(FrameSource):
    """7-Scenes layout: frame-XXXXXX.color.{jpg,png}, .depth.png (mm; 0 and 65535 invalid), .pose.txt.

    Poses are camera-to-world; their rotations (orthonormal only to ~1e-4) are re-orthonormalised. 30 Hz
    timestamps. Colour and depth come from two cameras of the Kinect v1 that the dataset does not register: by
    default the depth is registered to the colour camera (:mod:`rrto_slam.data.registration`), the intrinsics are
    the colour camera's and the reference poses are moved from the depth camera (which KinectFusion tracked) to
    the colour camera. ``raw_depth=True`` keeps depth, intrinsics and poses as recorded. The depth camera's
    intrinsics come from camera-intrinsics.txt, else the dataset's nominal 585/585/320/240 at 640x480.
    """

    kind = "7-Scenes"
    NOMINAL = (585.0, 585.0, 320.0, 240.0)
    _COLOR = re.compile(r"frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)

    def __init__(self, path: str | Path, *, raw_depth: bool = False, **kw) -> None:
        super().__init__(path, **kw)
        self.raw_depth = raw_depth
        frames = sorted(
            ((int(m.group(1)), p) for p in self.path.iterdir() if (m := self._COLOR.match(p.name))),
            key=lambda x: x[0],
        )
        if not frames:
            raise InputError(f"{self.path}: no frame-XXXXXX.color.jpg/png files")
        self._ids = [i for i, _ in frames]
        self._color = [p for _, p in frames]
        self._depth = [self.path / f"frame-{i:06d}.depth.png" for i in self._ids]
        self._pose_files = [self.path / f"frame-{i:06d}.pose.txt" for i in self._ids]
        self.has_depth = self._depth[0].is_file()
        self.has_poses = self._pose_files[0].is_file()
        self._native_size = _image_size(self._color[0])
        calib = _folder_calibration(self.path, self._native_size, ("camera-intrinsics.txt",))
        depth_camera = calib[0] if calib else Intrinsics(*self.NOMINAL, 640, 480).scaled(*self._native_size)
        register = self.has_depth and not raw_depth
        self._native_intrinsics = (self._intrinsics_override
                                   or (seven_scenes_colour(*self._native_size) if register else depth_camera))
        self._timestamps = np.array(self._ids, dtype=np.float64) / 30.0
        self._finish_init()
        self.registration = (DepthRegistration(depth_camera, self.native_intrinsics, SEVEN_SCENES_TRANSLATION)
                             if register else None)

    def options(self) -> dict:
        return {"raw_depth": True} if self.raw_depth else {}

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        rgb = _read_image(self._color[i])
        depth = None
        if self.has_depth:
            if not self._depth[i].is_file():
                raise InputError(f"{self._depth[i]}: depth image missing")
            depth = _read_depth_png(self._depth[i], 1000.0, invalid_raw=(0, 65535))
            if self.registration is not None:
                if depth.shape != rgb.shape[:2]:
                    raise InputError(f"{self._depth[i]}: depth is {depth.shape[1]}x{depth.shape[0]} but colour is "
                                     f"{rgb.shape[1]}x{rgb.shape[0]}")
                depth = self.registration.warp(depth)
        return rgb, depth

    def _pose(self, i: int) -> np.ndarray | None:
        if not self.has_poses:
            return None
        f = self._pose_files[i]
        try:
            vals = np.array(f.read_text().split(), dtype=np.float64)
        except FileNotFoundError:
            raise InputError(f"{f}: pose file missing") from None
        except ValueError:
            raise InputError(f"{f}: pose file holds non-numeric values") from None
        if vals.size != 16:
            raise InputError(f"{f}: expected a 4x4 matrix (16 numbers), found {vals.size}")
        pose = check_pose(vals.reshape(4, 4), str(f))
        return pose if self.registration is None else self.registration.colour_pose(pose)

    def _colour_file(self, i: int) -> Path:
        return self._color[i]

    def _depth_file(self, i: int) -> Path | None:
        if self.has_depth and not self._depth[i].is_file():
            raise InputError(f"{self._depth[i]}: depth image missing")
        return self._depth[i] if self.has_depth else None

    def _frame_name(self, i: int) -> str:
        return str(self._color[i])


class ColmapSource(FrameSource):
    """A COLMAP model (``sparse/0`` or ``sparse``, text or binary) beside an ``images/`` folder.

    The layout CF-3DGS uses for Tanks and Temples. Intrinsics, distortion and reference poses come from the model;
    frames are the model's images in natural name order. Fisheye models are not undistorted (a warning says so).
    """

    kind = "COLMAP"
    has_poses = True

    def __init__(self, path: str | Path, *, fps: float = 30.0, **kw) -> None:
        super().__init__(path, **kw)
        model_dir = find_colmap_model(self.path)
        if model_dir is None:
            raise InputError(f"{self.path}: no COLMAP model under sparse/0 or sparse")
        model = read_colmap_model(model_dir)
        if not model.images:
            raise InputError(f"{model_dir}: the COLMAP model holds no images")
        image_dir = self.path / "images"
        self._files = [image_dir / im.name for im in model.images]
        missing = [f for f in self._files if not f.is_file()]
        if missing:
            raise InputError(f"{missing[0]}: image named in the COLMAP model is missing ({len(missing)} missing)")
        cams = {im.camera_id for im in model.images}
        if len(cams) > 1:
            log.warning("%s: %d cameras in the model; using the first image's camera for all", model_dir, len(cams))
        cam = model.cameras[model.images[0].camera_id]
        dist = cam.opencv_distortion()
        if dist is None and cam.has_distortion:
            log.warning("%s: camera model %s is not undistorted (radial-tangential models are: SIMPLE_RADIAL, "
                        "RADIAL, OPENCV, FULL_OPENCV)", model_dir, cam.model)
        self._native_size = _image_size(self._files[0])
        self._set_camera((cam.intrinsics().scaled(*self._native_size), dist))
        self._gt = [check_pose(geometry.invert(torch.from_numpy(im.world_to_camera)).numpy(), f"{model_dir} {im.name}")
                    for im in model.images]
        self._timestamps = np.arange(len(self._files)) / fps
        self._finish_init()

    def _load(self, i: int) -> tuple[np.ndarray, None]:
        return _read_image(self._files[i]), None

    def _colour_file(self, i: int) -> Path:
        return self._files[i]

    def _pose(self, i: int) -> np.ndarray:
        return self._gt[i]

    def _frame_name(self, i: int) -> str:
        return str(self._files[i])


def detect_source(path: str | Path) -> type[FrameSource]:
    """The source class for ``path``; raises InputError naming what was looked for."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() in VIDEO_EXTENSIONS:
            return VideoSource
        raise InputError(f"{p}: not a video ({', '.join(sorted(VIDEO_EXTENSIONS))}) and not a folder")
    if (p / "rgb.txt").is_file():
        return TumRgbdSource
    if any(SevenScenesSource._COLOR.match(q.name) for q in p.iterdir()):
        return SevenScenesSource
    if find_colmap_model(p) is not None and (p / "images").is_dir():
        return ColmapSource
    if any(q.suffix.lower() in IMAGE_EXTENSIONS for q in p.iterdir()) or (p / "images").is_dir():
        return ImageFolderSource
    raise InputError(f"{p}: not a TUM RGB-D, 7-Scenes, COLMAP or image folder (nothing recognised inside)")


def open_source(path: str | Path, **options) -> FrameSource:
    """Open ``path`` as the source it looks like. ``options``: stride, max_frames, resolution, intrinsics, and
    ``raw_depth`` (7-Scenes: depth as recorded, not registered to the colour camera)."""
    cls = detect_source(path)
    if options.get("raw_depth") and cls is not SevenScenesSource:
        raise InputError(f"{path}: --raw-depth applies to 7-Scenes input only (this is {cls.kind} input)")
    if cls is not SevenScenesSource:
        options.pop("raw_depth", None)
    return cls(path, **options)
