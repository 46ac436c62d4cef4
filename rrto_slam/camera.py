"""Pinhole intrinsics.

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
        return cls(*vals, int(width), int(height))

    @classmethod
    def from_file(cls, path: str | Path, width: int, height: int) -> Intrinsics:
        """From a file holding a 3x3 K (7-Scenes' camera-intrinsics.txt) or one line ``fx fy cx cy``."""
        path = Path(path)
        try:
            vals = np.array(path.read_text().replace(",", " ").split(), dtype=np.float64)
        except FileNotFoundError:
            raise IntrinsicsError(f"{path}: intrinsics file not found") from None
        except ValueError:
            raise IntrinsicsError(f"{path}: intrinsics file holds non-numeric values") from None
        if vals.size == 9:
            return cls.from_matrix(vals.reshape(3, 3), width, height)
        if vals.size == 4:
            return cls(*map(float, vals), int(width), int(height))
        raise IntrinsicsError(f"{path}: expected a 3x3 matrix or 'fx fy cx cy', found {vals.size} numbers")

    # -- derived --------------------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the field's name for it
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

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
