"""Depth registered to the colour camera, for RGB-D sensors whose two cameras record separately.

A Kinect v1 (7-Scenes) records depth with its infrared camera and colour with a second camera beside it, with
another focal length. Lifting colour pixels with the depth found at the same pixel index then pairs each colour
with the depth of a point a few pixels (up to ten at 640x480) away. :class:`DepthRegistration` reprojects every depth
pixel into the colour camera, nearest surface first, so colour pixel and depth describe the same point.

Model: ``X_colour = X_depth + t`` (the cameras' rotation is taken as the identity), depth pixels back-projected
with the depth camera's intrinsics and projected with the colour camera's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rrto_slam.camera import Intrinsics


@dataclass(frozen=True)
class DepthRegistration:
    """How a depth camera relates to the colour camera whose images it accompanies.

    Attributes:
        depth: intrinsics of the depth camera at the depth images' size.
        colour: intrinsics of the colour camera at the colour images' size.
        translation: ``t`` in ``X_colour = X_depth + t`` (metres).
    """

    depth: Intrinsics
    colour: Intrinsics
    translation: tuple[float, float, float]

    def colour_from_depth(self) -> np.ndarray:
        """4x4 transform of points from depth-camera to colour-camera coordinates."""
        t = np.eye(4)
        t[:3, 3] = self.translation
        return t

    def colour_pose(self, depth_camera_to_world: np.ndarray) -> np.ndarray:
        """The colour camera's camera-to-world pose, given the depth camera's."""
        return depth_camera_to_world @ np.linalg.inv(self.colour_from_depth())

    def warp(self, depth: np.ndarray) -> np.ndarray:
        """The depth image (H_d, W_d) seen from the colour camera: (H_c, W_c) z-depth in the colour camera, the
        nearest surface where several depth pixels land on one colour pixel, 0 where none lands (occluded from the
        depth camera, or outside its view)."""
        d, c = self.depth, self.colour
        if depth.shape != (d.height, d.width):
            raise ValueError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, the depth camera {d.width}x{d.height}")
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        x = (u - d.cx) / d.fx * z + self.translation[0]
        y = (v - d.cy) / d.fy * z + self.translation[1]
        z = z + self.translation[2]
        ahead = z > 1e-3
        x, y, z = x[ahead], y[ahead], z[ahead]
        uc = np.rint(c.fx * x / z + c.cx).astype(np.int64)
        vc = np.rint(c.fy * y / z + c.cy).astype(np.int64)
        inside = (uc >= 0) & (uc < c.width) & (vc >= 0) & (vc < c.height)
        pix, z = vc[inside] * c.width + uc[inside], z[inside]
        order = np.lexsort((z, pix))  # by pixel, nearest first
        pix, z = pix[order], z[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        out = np.zeros(c.width * c.height, dtype=np.float32)
        out[pix[first]] = z[first]
        return out.reshape(c.height, c.width)


# 7-Scenes' Kinect v1, measured on redkitchen by tools/depth_registration.py (the alignment of registered depth
# edges with colour edges): fx, fy, cx, cy of the colour camera at 640x480 and t (metres), X_colour = X_depth + t.
# The depth camera's intrinsics are the dataset's (585 / 320 / 240, camera-intrinsics.txt).
SEVEN_SCENES_COLOUR = (530.0, 530.0, 320.0, 240.0)
SEVEN_SCENES_TRANSLATION = (-0.025, 0.0, 0.0)


def seven_scenes_colour(width: int, height: int) -> Intrinsics:
    """The 7-Scenes colour camera's intrinsics at an image size."""
    return Intrinsics(*SEVEN_SCENES_COLOUR, 640, 480).scaled(width, height)
