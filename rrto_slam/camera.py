"""Pinhole intrinsics, and the undistortion of a camera with lens distortion onto a pinhole one.

Pixel convention (OpenCV): the centre of pixel ``(row i, column j)`` is at image coordinates ``(u, v) = (j, i)``,
so a W-pixel-wide image spans u in [-0.5, W - 0.5]. Resizing by ``s`` therefore maps ``c -> (c + 0.5) s - 0.5``
(what ``cv2.resize`` does to pixel centres), and focal lengths scale by ``s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rrto_slam.errors import InputError


class IntrinsicsError(InputError):
    """Intrinsics that cannot describe a camera (non-positive focal length, principal point off the image)."""


MIN_FOV_DEG, MAX_FOV_DEG = 0.5, 179.0  # the fields of view a user's camera may have (Intrinsics.checked_plausible)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in vals):
            raise IntrinsicsError(f"intrinsics must be finite, got fx,fy,cx,cy = {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise IntrinsicsError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise IntrinsicsError(f"image size must be positive, got {self.width}x{self.height}")
        if not (-0.5 <= self.cx <= self.width - 0.5 and -0.5 <= self.cy <= self.height - 0.5):
            raise IntrinsicsError(
                f"principal point ({self.cx}, {self.cy}) lies outside the {self.width}x{self.height} image"
            )

    # -- construction ---------------------------------------------------------------------------------------
    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float = 79.0, axis: str = "x") -> Intrinsics:
        """Square pixels, centred principal point, field of view ``fov_deg`` along ``axis`` ('x' or 'y')."""
        if not 0 < fov_deg < 180:
            raise IntrinsicsError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
        span = width if axis == "x" else height
        f = 0.5 * span / math.tan(math.radians(fov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    @classmethod
    def from_matrix(cls, k: np.ndarray, width: int, height: int) -> Intrinsics:
        k = np.asarray(k, dtype=np.float64)
        if k.shape != (3, 3):
            raise IntrinsicsError(f"K must be 3x3, got shape {k.shape}")
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(width), int(height))

    @classmethod
    def parse(cls, text: str, width: int, height: int) -> Intrinsics:
        """From a ``"fx,fy,cx,cy"`` string (commas or spaces)."""
        parts = text.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise IntrinsicsError(f"intrinsics must be four numbers 'fx,fy,cx,cy', got {text!r}") from None
        if len(vals) != 4:
            raise IntrinsicsError(f"intrinsics must be four numbers 'fx,fy,cx,cy', got {text!r}")
        return cls(*vals, int(width), int(height)).checked_plausible("--intrinsics")

    def checked_plausible(self, where: str) -> Intrinsics:
        """The camera a user gave, refused where its focal lengths give a field of view no camera has (under
        ``MIN_FOV_DEG`` or over ``MAX_FOV_DEG`` across the image): a focal of 1e-30 or 1e30 is a typo, not a lens."""
        for name, f, span in (("fx", self.fx, self.width), ("fy", self.fy, self.height)):
            fov = math.degrees(2 * math.atan(0.5 * span / f))
            if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
                raise IntrinsicsError(f"{where}: {name}={f:g} px gives a {fov:.3g} degree field of view across "
                                      f"{span} pixels; a camera's is {MIN_FOV_DEG}-{MAX_FOV_DEG} degrees (are the "
                                      "intrinsics at this resolution?)")
        return self

    @classmethod
    def from_file(cls, path: str | Path, width: int, height: int) -> Intrinsics:
        """The pinhole part of :func:`read_calibration`."""
        return read_calibration(path, width, height)[0]

    # -- derived --------------------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the field's name for it
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def focal(self) -> float:
        """The mean focal length (pixels): how many pixels one radian of view spans, on average over both axes."""
        return 0.5 * (self.fx + self.fy)

    def pixels_of_width(self, px: float, ref_width: int) -> float:
        """``px`` pixels of an image ``ref_width`` wide, in pixels of this one: the same fraction of the width, and
        never fewer than ``px`` of this image's own (``ref_width`` 0: ``px`` as given). Thresholds stated at the
        tracking resolution keep their angle of view at finer ones."""
        return px * max(1.0, self.width / ref_width) if ref_width > 0 else px

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera seen at another image size (pixel-centre convention, see module docstring)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, int(width), int(height)
        )

    def to_string(self) -> str:
        return f"{self.fx:.6g},{self.fy:.6g},{self.cx:.6g},{self.cy:.6g}"

    # -- projection -----------------------------------------------------------------------------------------
    def project(self, points_cam: torch.Tensor) -> torch.Tensor:
        """Camera-frame points (..., 3) -> pixel coordinates (..., 2). No clipping; z must be > 0."""
        z = points_cam[..., 2]
        return torch.stack(
            [self.fx * points_cam[..., 0] / z + self.cx, self.fy * points_cam[..., 1] / z + self.cy], dim=-1
        )

    def unproject(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates (..., 2) and z-depth (...) -> camera-frame points (..., 3)."""
        x = (uv[..., 0] - self.cx) / self.fx * depth
        y = (uv[..., 1] - self.cy) / self.fy * depth
        return torch.stack([x, y, depth], dim=-1)

    def pixel_grid(self, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu") -> torch.Tensor:
        """Pixel-centre coordinates (H, W, 2) as (u, v)."""
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=dtype, device=device),
            torch.arange(self.width, dtype=dtype, device=device),
            indexing="ij",
        )
        return torch.stack([u, v], dim=-1)

    def backproject_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Depth map (H, W) -> camera-frame points (H, W, 3), one per pixel centre."""
        return self.unproject(self.pixel_grid(depth.dtype, depth.device), depth)


DISTORTION_HELP = "k1,k2,p1,p2[,k3[,k4,k5,k6]] (OpenCV's order; the camera the intrinsics describe)"


def check_distortion(coeffs, where: str = "--distortion") -> tuple[float, ...] | None:
    """OpenCV distortion coefficients (4, 5 or 8 of them) as a tuple; ``None`` where all are zero (a pinhole)."""
    vals = tuple(float(c) for c in coeffs)
    if len(vals) not in (4, 5, 8):
        raise IntrinsicsError(f"{where}: distortion takes 4, 5 or 8 numbers {DISTORTION_HELP}, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise IntrinsicsError(f"{where}: distortion coefficients must be finite, got {vals}")
    return vals if any(vals) else None


def parse_distortion(text: str) -> tuple[float, ...] | None:
    """From a ``"k1,k2,p1,p2[,k3]"`` string (commas or spaces)."""
    try:
        vals = [float(p) for p in text.replace(",", " ").split()]
    except ValueError:
        raise IntrinsicsError(f"--distortion must be numbers {DISTORTION_HELP}, got {text!r}") from None
    return check_distortion(vals)


def read_calibration(path: str | Path, width: int, height: int) -> tuple[Intrinsics, tuple[float, ...] | None]:
    """An intrinsics file: a 3x3 K (7-Scenes' camera-intrinsics.txt) or one line ``fx fy cx cy``, then optionally
    one line of distortion coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6]]`` (OpenCV's order). Returns the camera and
    its distortion (``None`` for none)."""
    path = Path(path)
    try:
        rows = [line.replace(",", " ").split() for line in path.read_text().splitlines()]
        rows = [[float(v) for v in r] for r in rows if r and not r[0].startswith("#")]
    except FileNotFoundError:
        raise IntrinsicsError(f"{path}: intrinsics file not found") from None
    except IsADirectoryError:
        raise IntrinsicsError(f"{path}: a folder; the intrinsics file is a text file ('fx fy cx cy' or a 3x3 "
                              "K)") from None
    except OSError as exc:
        raise IntrinsicsError(f"{path}: cannot read the intrinsics file ({exc.strerror})") from None
    except (ValueError, UnicodeDecodeError):
        raise IntrinsicsError(f"{path}: intrinsics file holds non-numeric values") from None
    k_lines = 3 if rows and len(rows[0]) == 3 else 1  # a 3x3 K row by row, or K on one line
    k_rows, rest = rows[:k_lines], rows[k_lines:]
    if sum(len(r) for r in k_rows) not in (4, 9) or any(len(r) != 3 for r in k_rows[1:]) or len(rest) > 1:
        raise IntrinsicsError(f"{path}: expected a 3x3 matrix or 'fx fy cx cy', then optionally one line of "
                              f"distortion {DISTORTION_HELP}")
    dist = check_distortion(rest[0], str(path)) if rest else None
    vals = np.array([v for r in k_rows for v in r])
    cam = (Intrinsics.from_matrix(vals.reshape(3, 3), width, height) if vals.size == 9
           else Intrinsics(*map(float, vals), int(width), int(height)))
    return cam.checked_plausible(str(path)), dist


class Undistortion:
    """Lens distortion (OpenCV's radial-tangential model) removed once per frame, onto a pinhole camera.

    The pinhole camera (:attr:`camera`, same image size) is the one COLMAP's undistorter picks with no blank
    pixels: every pixel of the undistorted image sees the scene (``cv2.getOptimalNewCameraMatrix`` with alpha 0).
    Colour is resampled bilinearly. Depth is resampled bilinearly where the source pixel's 3x3 neighbourhood is
    valid and smooth (within ``DEPTH_SMOOTH`` of its nearest depth) and by nearest neighbour elsewhere, so no depth
    is blended across an edge or with an invalid pixel, and a slanted wall keeps its slope (nearest alone moves
    each depth by up to half a pixel, a bias the tracker's depth term then sees).
    """

    def __init__(self, camera: Intrinsics, coeffs: tuple[float, ...]):
        import cv2

        self.distorted = camera
        self.coeffs = tuple(coeffs)
        size = (camera.width, camera.height)
        d = np.asarray(self.coeffs, np.float64)
        new_k, _ = cv2.getOptimalNewCameraMatrix(camera.K, d, size, 0, size)
        try:
            self.camera = Intrinsics.from_matrix(new_k, *size)
        except IntrinsicsError:
            raise IntrinsicsError(f"distortion {self.coeffs} of the {size[0]}x{size[1]} camera maps the image to no "
                                  "pinhole camera (check the coefficients and their order, k1,k2,p1,p2[,k3])") from None
        self._maps = cv2.initUndistortRectifyMap(camera.K, d, None, new_k, size, cv2.CV_32FC1)

    def apply(self, rgb: np.ndarray, depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Undistorted colour (H, W, 3) and depth (H, W) of a frame of the distorted camera's size."""
        return remap_frame(rgb, depth, self._maps)


DEPTH_SMOOTH = 0.05  # relative depth spread of a 3x3 neighbourhood below which depth is resampled bilinearly


def depth_extremes(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least and the greatest depth of each pixel's 3x3 neighbourhood (float32; 0 marks no measurement)."""
    import cv2

    depth = np.ascontiguousarray(depth, np.float32)
    box = np.ones((3, 3), np.uint8)
    return cv2.erode(depth, box), cv2.dilate(depth, box)


def smooth_depth(lo, hi, spread: float = DEPTH_SMOOTH):
    """Where a neighbourhood whose extremes are ``lo`` and ``hi`` (:func:`depth_extremes`; numpy arrays or tensors)
    is measured throughout and spreads by at most ``spread`` of its depth: a surface, not an edge or a hole's
    border."""
    return (lo > 0) & (hi - lo <= spread * lo)


def remap_frame(rgb: np.ndarray, depth: np.ndarray | None, maps: tuple[np.ndarray, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """A frame resampled by ``cv2.remap`` maps (:class:`Undistortion`'s rules): colour bilinearly; depth
    bilinearly where the source pixel's 3x3 neighbourhood is valid and smooth (within ``DEPTH_SMOOTH`` of its
    nearest depth) and by nearest neighbour elsewhere."""
    import cv2

    mx, my = maps
    rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if depth is None:
        return rgb, None

    def sample(img, how):
        return cv2.remap(img, mx, my, how, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    depth = np.ascontiguousarray(depth, np.float32)
    lo, hi = depth_extremes(depth)
    smooth = smooth_depth(sample(lo, cv2.INTER_NEAREST), sample(hi, cv2.INTER_NEAREST))
    return rgb, np.where(smooth, sample(depth, cv2.INTER_LINEAR), sample(depth, cv2.INTER_NEAREST))
