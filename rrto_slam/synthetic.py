"""Procedural textured scenes with exact ground truth, ray-cast in NumPy.

A room (textured walls, floor and ceiling) holding a few spheres and boxes, each surface with its own
band-limited procedural texture (sums of random 3D gratings, several scales, per-channel mixes: no flat
colours), seen along a known camera path. Everything is deterministic from the seed. Variations that make
monocular tracking harder: a ``large`` room (a hall three times as wide, deep and high: distant walls, little
parallax), ``weak`` texture (room faces painted nearly flat: only the objects carry detail) and ``forward`` motion
(the camera looks where it goes: the parallax vanishes at the image centre).

World frame: y points down (OpenCV-like), the floor is at y = +ROOM_HALF[1]. Poses written are
camera-to-world, camera axes OpenCV.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.evaluation import path_length

ROOM_HALF = np.array([3.0, 1.5, 3.0])  # half extents of the room box (m)
ROOMS = {"default": 1.0, "large": 3.0}  # room sizes: the factor on ROOM_HALF (and on where the objects stand)
TEXTURES = ("rich", "weak", "mirrored")
STEP_M = 0.03  # nominal camera travel per frame (m)
TEXTURE_FREQS = (0.6, 12.0)  # grating frequencies, cycles per metre: band-limited for 2 cm pixels at 2 m
DEPTH_FACTOR = 5000.0  # TUM RGB-D depth PNG scale
FPS = 30.0


@dataclass
class _Surface:
    base: np.ndarray  # (3,) mean colour
    dirs: np.ndarray  # (K, 3) grating directions scaled by 2 pi f
    phases: np.ndarray  # (K,)
    mix: np.ndarray  # (K, 3) per-channel amplitude


@dataclass
class Scene:
    spheres: np.ndarray  # (S, 4) centre xyz, radius
    boxes: np.ndarray  # (B, 6) min xyz, max xyz
    surfaces: list[_Surface]  # 6 room faces, then spheres, then boxes
    half: np.ndarray = field(default_factory=lambda: ROOM_HALF.copy())  # the room box's half extents (m)
    mirrored: bool = False  # the scene is the same after a half turn about the room's vertical axis


def make_scene(seed: int, room: str = "default", texture: str = "rich") -> Scene:
    """The scene of ``seed``: ``room`` one of ROOMS, ``texture`` ``rich``, ``weak`` (room faces nearly flat:
    a twentieth of the contrast, nothing finer than 1.5 cycles per metre; the objects keep their texture) or
    ``mirrored`` (rich, and the whole scene, objects and textures, the same after a half turn about the room's
    vertical axis: every view has a twin seen from the opposite side of the room, a trap for loop closure; the
    objects' twins stand in the near half, so only a path within 1.5 m of the centre, such as ``loop``, is clear)."""
    if room not in ROOMS:
        raise ValueError(f"room must be one of {', '.join(ROOMS)}, got {room!r}")
    if texture not in TEXTURES:
        raise ValueError(f"texture must be one of {', '.join(TEXTURES)}, got {texture!r}")
    # Objects stand in the far half of the room (z >= 1.5 m, times the room's factor), clear of every camera path
    # camera_path() makes; the floor is y = half[1] whatever the room.
    g = ROOMS[room]
    half = ROOM_HALF * g
    rng = np.random.default_rng(seed)
    spheres = []
    for _ in range(3):
        r = rng.uniform(0.25, 0.5)
        c = np.array([g * rng.uniform(-2.2, 2.2), half[1] - r - rng.uniform(0, 0.6), g * rng.uniform(1.6 + r, 2.9 - r)])
        spheres.append([*c, r])
    boxes = []
    for _ in range(3):
        size = rng.uniform([0.4, 0.4, 0.4], [1.0, 1.2, 1.0])
        lo = np.array([g * rng.uniform(-2.8, 2.8 - size[0]), half[1] - size[1], g * rng.uniform(1.5, 2.9 - size[2])])
        boxes.append([*lo, *(lo + size)])
    n_surf = 6 + len(spheres) + len(boxes)
    surfaces = []
    for i in range(n_surf):
        weak = texture == "weak" and i < 6
        k = 24
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        f = np.exp(rng.uniform(np.log(TEXTURE_FREQS[0]), np.log(TEXTURE_FREQS[1]), size=k))
        # mostly luminance texture with some chroma, amplitude falling with frequency (natural-image-like)
        amp = 0.35 * (f / TEXTURE_FREQS[0]) ** -0.35 / np.sqrt(k)
        mix = amp[:, None] * (rng.normal(size=(k, 1)) + 0.35 * rng.normal(size=(k, 3)))
        if i < 6 and g > 1:
            f = f / g  # a hall's walls are seen from g times as far: their texture is as coarse on the image
        if weak:
            mix = mix * np.where(f <= 1.5, 0.05, 0.0)[:, None]
        surfaces.append(_Surface(rng.uniform(0.25, 0.75, size=3), d * (2 * np.pi * f)[:, None],
                                 rng.uniform(0, 2 * np.pi, size=k), mix))
    if texture != "mirrored":
        return Scene(np.array(spheres), np.array(boxes), surfaces, half)
    # the half turn (x, y, z) -> (-x, y, -z) swaps the walls +x / -x and +z / -z: each pair shares one texture, and
    # each object's twin its texture (shading sums each texture at a point and at its half-turned image)
    faces = [surfaces[0], surfaces[0], surfaces[2], surfaces[3], surfaces[4], surfaces[4]]
    objects = surfaces[6:]
    twin_spheres = [[-x, y, -z, r] for x, y, z, r in spheres]
    twin_boxes = [[-b[3], b[1], -b[5], -b[0], b[4], -b[2]] for b in boxes]
    surfaces = faces + objects[:3] + objects[:3] + objects[3:] + objects[3:]
    return Scene(np.array(spheres + twin_spheres), np.array(boxes + twin_boxes), surfaces, half, mirrored=True)


def _shade(scene: Scene, surf_id: np.ndarray, points: np.ndarray) -> np.ndarray:
    out = np.zeros(points.shape, np.float64)
    for s, surf in enumerate(scene.surfaces):
        sel = surf_id == s
        if not sel.any():
            continue
        waves = np.sin(points[sel] @ surf.dirs.T + surf.phases)  # (P, K)
        if scene.mirrored:
            turned = points[sel] * np.array([-1.0, 1.0, -1.0])
            waves = (waves + np.sin(turned @ surf.dirs.T + surf.phases)) / np.sqrt(2.0)
        out[sel] = surf.base + waves @ surf.mix
    return np.clip(out, 0.02, 0.98)


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast ``dirs`` (P, 3) from ``origin`` (3,); returns ray parameter t (P,) and surface id (P,)."""
    t_best = np.full(len(dirs), np.inf)
    sid = np.full(len(dirs), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        # room faces, seen from inside: for each axis the wall the ray is heading to
        for axis in range(3):
            d = dirs[:, axis]
            for sign, face in ((1, 2 * axis), (-1, 2 * axis + 1)):
                t = (sign * scene.half[axis] - origin[axis]) / d
                hit = (t > 0) & (t < t_best)
                t_best[hit], sid[hit] = t[hit], face
        for i, (cx, cy, cz, r) in enumerate(scene.spheres):
            oc = origin - np.array([cx, cy, cz])
            a = (dirs * dirs).sum(1)
            b = 2 * dirs @ oc
            c = oc @ oc - r * r
            disc = b * b - 4 * a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            hit = (disc > 0) & (t > 1e-6) & (t < t_best)
            t_best[hit], sid[hit] = t[hit], 6 + i
        for i, box in enumerate(scene.boxes):
            t0 = (box[:3] - origin) / dirs
            t1 = (box[3:] - origin) / dirs
            tmin = np.minimum(t0, t1).max(1)
            tmax = np.maximum(t0, t1).min(1)
            hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < t_best)
            t_best[hit], sid[hit] = tmin[hit], 6 + len(scene.spheres) + i
    return t_best, sid


def render_view(scene: Scene, camera: Intrinsics, cam_to_world: np.ndarray, supersample: int = 2,
                distortion: tuple[float, ...] | None = None,
                row_poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Colour (H, W, 3) float32 in [0, 1] (box-filtered over ``supersample``^2 rays) and z-depth (H, W).

    With ``distortion`` (OpenCV coefficients) the image is that of a camera with lens distortion: each pixel's ray
    is its position undistorted (exactly, by iteration), not a resampled pinhole image. With ``row_poses`` (H, 4,
    4) every row is seen from its own camera-to-world pose (a rolling shutter) instead of ``cam_to_world``.
    """
    h, w, s = camera.height, camera.width, supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    v, u = np.meshgrid(np.arange(h)[:, None] + offs[None, :], np.arange(w)[:, None] + offs[None, :], indexing="ij")
    u, v = u.reshape(h, s, w, s).transpose(0, 2, 1, 3), v.reshape(h, s, w, s).transpose(0, 2, 1, 3)
    rays = _pixel_rays(camera, u, v, distortion)  # (h, w, s, s, 3)
    # exact z-depth at the pixel centre (the ray with camera-z component 1 has t == z)
    vc, uc = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    centre = _pixel_rays(camera, uc, vc, distortion)  # (h, w, 3)
    blocks = [(slice(0, h), cam_to_world)] if row_poses is None else [(slice(r, r + 1), row_poses[r]) for r in range(h)]
    rgb, depth = np.empty((h, w, 3)), np.empty((h, w))
    for rows, pose in blocks:
        rot, origin = pose[:3, :3], pose[:3, 3]
        dirs = rays[rows].reshape(-1, 3) @ rot.T
        t, sid = cast(scene, origin, dirs)
        shade = _shade(scene, sid, origin + t[:, None] * dirs)
        rgb[rows] = shade.reshape(-1, w, s * s, 3).mean(2)
        depth[rows] = cast(scene, origin, centre[rows].reshape(-1, 3) @ rot.T)[0].reshape(-1, w)
    return rgb.astype(np.float32), depth.astype(np.float32)


def pose_at(path: np.ndarray, x: float) -> np.ndarray:
    """Camera-to-world pose at fractional index ``x`` of ``path`` (N, 4, 4): rotation along the geodesic and position
    along the line between the two poses around ``x`` (extrapolated past either end)."""
    import torch

    from rrto_slam.geometry import so3_exp, so3_log

    k = int(np.clip(np.floor(x), 0, len(path) - 2))
    a, b = path[k], path[k + 1]
    turn = so3_log(torch.from_numpy(a[:3, :3].T @ b[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = a[:3, :3] @ so3_exp((x - k) * turn).numpy()
    out[:3, 3] = a[:3, 3] + (x - k) * (b[:3, 3] - a[:3, 3])
    return out


def _pixel_rays(camera: Intrinsics, u: np.ndarray, v: np.ndarray, distortion) -> np.ndarray:
    """Camera-frame rays (..., 3) with z = 1 through pixel positions (u, v) of ``camera`` (with its distortion)."""
    if not distortion:
        return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2).astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    xy = cv2.undistortPoints(pts, camera.K, np.asarray(distortion, np.float64), criteria=criteria)
    xy = xy.reshape(*u.shape, 2)
    return np.concatenate([xy, np.ones((*u.shape, 1))], -1)


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking at ``target``, image y towards world +y (down)."""
    fwd = target - position
    fwd /= np.linalg.norm(fwd)
    right = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], axis=1)
    pose[:3, 3] = position
    return pose


MOTIONS = ("smooth", "jerky", "pauses", "forward", "turns", "loop")
LOOP_RADIUS = 1.0  # the ``loop`` motion's circle about the room's centre (m)


def camera_path(n_frames: int, seed: int, motion: str = "smooth") -> np.ndarray:
    """(N, 4, 4) camera-to-world poses: about ``STEP_M`` of travel and 1 degree of turn per frame.

    ``smooth``: a slow Lissajous drift with a gently swinging gaze. ``jerky``: the same speed, but every 4-8 frames
    the camera jolts (for one frame it stops and its gaze jumps by 4-8 degrees, as a hand-held camera shakes) and
    then travels on in a new direction with a new swing: what a gated motion prior must survive. ``pauses``: the
    smooth path, but the camera stands still for 5 frames from a third of the way, and from half way turns on the
    spot (1 degree per frame, no travel) for 6 frames: the stretches without parallax that monocular depth must
    survive without rescaling the scene. ``forward``: the camera travels an oval (3.6 x 2.8 m) in the near half of
    the room and looks along its way, its gaze swinging by 2 degrees: forward motion, whose parallax vanishes at the
    focus of expansion in the middle of the image. ``turns``: a hand-held camera turned about its own axes, as in
    TUM RGB-D freiburg1_rpy: yaw, pitch and roll swing by up to 30, 15 and 10 degrees (at most 3, 1.5 and 1 degrees
    a frame) while the camera drifts by 4 mm a frame. ``loop``: the camera circles the room's centre (radius 1 m,
    ``STEP_M`` a frame: 209 frames a lap) looking outwards, 20 degrees towards its way, its height and gaze gently
    swinging: after a lap it sees again what it saw first, a closed loop.
    """
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    rng = np.random.default_rng(seed + 1)
    pos = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.1), rng.uniform(-1.2, -0.6)])
    yaw = rng.uniform(-0.4, 0.4)
    poses = []
    if motion == "forward":
        return _forward_path(n_frames, rng)
    if motion == "turns":
        return _turns_path(n_frames, pos, yaw, rng)
    if motion == "loop":
        return _loop_path(n_frames, rng)
    if motion in ("smooth", "pauses"):
        phase = rng.uniform(0, 2 * np.pi, size=4)
        travel, turn = _pause_schedule(n_frames) if motion == "pauses" else (np.arange(n_frames) * STEP_M,
                                                                             np.zeros(n_frames))
        for k in range(n_frames):
            s = travel[k]
            p = pos + np.array([0.9 * np.sin(s / 0.9 + phase[0]) - 0.9 * np.sin(phase[0]),
                                0.15 * np.sin(s / 0.5 + phase[1]) - 0.15 * np.sin(phase[1]),
                                0.6 * np.sin(s / 1.3 + phase[2]) - 0.6 * np.sin(phase[2])])
            a = yaw + 0.5 * np.sin(s / 1.7 + phase[3]) + turn[k]
            pitch = 0.12 * np.sin(s / 1.1)
            poses.append(look_at(p, p + np.array([np.sin(a), pitch, np.cos(a)])))
    else:
        vel = np.array([1.0, 0.0, 0.3])
        yaw_rate = 0.0
        p = pos.copy()
        a, pitch = yaw, 0.05
        next_change = 0
        for k in range(n_frames):
            if k == next_change:
                d = rng.normal(size=3) * [1.0, 0.25, 1.0]
                vel = d / np.linalg.norm(d)
                yaw_rate = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.5) * np.pi / 180
                next_change = k + int(rng.integers(4, 9))
                if k > 0:  # the jolt: no travel, an abrupt turn of the gaze
                    a += rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(4.0, 8.0))
                    pitch += np.radians(rng.uniform(-3.0, 3.0))
                    poses.append(look_at(p, p + np.array([np.sin(a), pitch, np.cos(a)])))
                    continue
            new_p = p + STEP_M * vel
            if np.any(np.abs(new_p) > ROOM_HALF * [0.45, 0.3, 0.45]):
                vel = -vel  # bounce off the allowed volume: another abrupt change
                new_p = p + STEP_M * vel
            p, a = new_p, a + yaw_rate
            poses.append(look_at(p, p + np.array([np.sin(a), pitch, np.cos(a)])))
    return np.stack(poses)


def _forward_path(n_frames: int, rng: np.random.Generator) -> np.ndarray:
    centre, radii = np.array([0.0, -0.1, -0.5]), np.array([1.8, 1.4])
    phase0 = rng.uniform(0, 2 * np.pi)
    sense = rng.choice([-1.0, 1.0])
    sway = rng.uniform(0, 2 * np.pi, size=2)
    # the oval's parameter advanced by arc length, so each frame travels STEP_M
    fine = np.linspace(0, 2 * np.pi, 4097)
    pts = np.stack([radii[0] * np.cos(fine), radii[1] * np.sin(fine)], 1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    poses = []
    start = np.interp(phase0, fine, arc)
    for k in range(n_frames):
        u = np.interp((start + sense * k * STEP_M) % arc[-1], arc, fine)
        p = centre + np.array([radii[0] * np.cos(u), 0.03 * np.sin(k * STEP_M / 0.7 + sway[0]), radii[1] * np.sin(u)])
        tangent = sense * np.array([-radii[0] * np.sin(u), 0.0, radii[1] * np.cos(u)])
        a = np.arctan2(tangent[0], tangent[2]) + np.radians(2.0) * np.sin(k * STEP_M / 0.5 + sway[1])
        poses.append(look_at(p, p + np.array([np.sin(a), 0.03, np.cos(a)])))
    return np.stack(poses)


def _loop_path(n_frames: int, rng: np.random.Generator) -> np.ndarray:
    phase0, sway = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi, size=2)
    poses = []
    for k in range(n_frames):
        u = phase0 + k * STEP_M / LOOP_RADIUS
        p = np.array([LOOP_RADIUS * np.sin(u), -0.1 + 0.05 * np.sin(u * 3 + sway[0]), LOOP_RADIUS * np.cos(u)])
        a = u + np.radians(20.0) + np.radians(5.0) * np.sin(u * 2 + sway[1])  # the gaze's yaw: outwards, ahead
        poses.append(look_at(p, p + np.array([np.sin(a), 0.05 * np.sin(u * 2), np.cos(a)])))
    return np.stack(poses)


def _turns_path(n_frames: int, pos: np.ndarray, yaw: float, rng: np.random.Generator) -> np.ndarray:
    phase = rng.uniform(0, 2 * np.pi, size=6)
    poses = []
    for k in range(n_frames):
        s = k * 0.004
        p = pos + np.array([0.3 * np.sin(s / 0.3 + phase[0]), 0.05 * np.sin(s / 0.2 + phase[1]),
                            0.2 * np.sin(s / 0.4 + phase[2])])
        a = yaw + np.radians(30.0) * np.sin(2 * np.pi * k / 63 + phase[3])
        pitch = np.radians(15.0) * np.sin(2 * np.pi * k / 63 + phase[4])
        pose = look_at(p, p + np.array([np.sin(a), np.tan(pitch), np.cos(a)]))
        roll = np.radians(10.0) * np.sin(2 * np.pi * k / 63 + phase[5])
        c, sn = np.cos(roll), np.sin(roll)
        pose[:3, :3] = pose[:3, :3] @ np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        poses.append(pose)
    return np.stack(poses)


def _pause_schedule(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Path parameter (metres travelled) and extra yaw (radians) per frame for the ``pauses`` motion."""
    still = range(n_frames // 3, n_frames // 3 + 5)
    spin = range(n_frames // 2, n_frames // 2 + 6)
    travel, turn = np.zeros(n_frames), np.zeros(n_frames)
    for k in range(1, n_frames):
        moving = k not in still and k not in spin
        travel[k] = travel[k - 1] + (STEP_M if moving else 0.0)
        turn[k] = turn[k - 1] + (np.radians(1.0) if k in spin else 0.0)
    return travel, turn


def default_intrinsics(width: int, height: int) -> Intrinsics:
    return Intrinsics.from_fov(width, height, fov_deg=60.0)


def write_sequence(out: str | Path, frames: int = 30, width: int = 160, height: int = 120, seed: int = 0,
                   motion: str = "smooth", video: bool = True, distortion: tuple[float, ...] | None = None,
                   camera: Intrinsics | None = None, speed: int = 1, room: str = "default",
                   texture: str = "rich", rolling_shutter: float = 0.0, overwrite: bool = False,
                   fov_deg: float | None = None, fps: float = FPS) -> dict:
    """Render a sequence into ``out`` in TUM RGB-D layout (+ video.mp4, intrinsics.txt, scene.json).

    ``out`` must be new or empty, or (with ``overwrite``) hold a sequence this generator wrote and nothing else,
    which is then replaced: the rule of every command that writes (:func:`_claim_folder`).

    ``distortion``: OpenCV coefficients of a lens the images are rendered through (colour and depth alike); the
    intrinsics files then carry them as their last line. ``camera``: the intrinsics (default: 60 degrees across).
    ``speed``: the camera covers ``speed`` frames of the path per frame (every ``speed``-th pose of a path
    ``speed`` times as long): faster motion, wider baselines, at the cost of ``frames`` renders. ``room`` and
    ``texture``: see :func:`make_scene`. ``rolling_shutter``: a readout time in seconds: row r of frame k is seen
    from the path's pose at ``t_k + (r / (H - 1) - 1/2) * rolling_shutter`` (colour and depth alike; the ground
    truth is the pose at ``t_k``, the middle row's). ``fov_deg``: the horizontal field of view of a square-pixel
    camera centred on the image (instead of ``camera``); ``fps``: the frame rate of the timestamps and the video.
    Returns the metadata written to scene.json (intrinsics, distortion, path length, frames, seed, motion).
    """
    from rrto_slam.errors import InputError
    from rrto_slam.file_interface import format_tum_trajectory, write_intrinsics, write_text_atomic

    if frames < 2:
        raise InputError(f"--frames {frames}: a sequence needs at least 2 frames")
    if width < 16 or height < 16:
        raise InputError(f"--width {width} --height {height}: the images must be at least 16x16")
    out = Path(out)
    _claim_folder(out, overwrite)
    try:
        (out / "rgb").mkdir(parents=True, exist_ok=True)
        (out / "depth").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot write the sequence ({exc.strerror})") from None
    if room not in ROOMS or texture not in TEXTURES:
        raise InputError(f"--room {room} --texture {texture}: rooms are {', '.join(ROOMS)}, textures "
                         f"{', '.join(TEXTURES)}")
    if fov_deg is not None and not 1.0 <= fov_deg <= 170.0:
        raise InputError(f"--fov {fov_deg}: a horizontal field of view in degrees, 1 to 170")
    if not (np.isfinite(fps) and 0 < fps <= 1000):
        raise InputError(f"--fps {fps}: frames per second, above 0 and at most 1000")
    if fov_deg is not None and camera is not None:
        raise InputError("give either a camera or a field of view, not both")
    scene = make_scene(seed, room, texture)
    if fov_deg is not None:
        camera = Intrinsics.from_fov(width, height, fov_deg=fov_deg)
    cam = camera.scaled(width, height) if camera is not None else default_intrinsics(width, height)
    if speed < 1:
        raise InputError(f"--speed {speed}: at least 1")
    path = camera_path(frames * speed, seed, motion)
    poses = path[::speed]
    if rolling_shutter < 0:
        raise InputError(f"--rolling-shutter {rolling_shutter}: a readout time in seconds, at least 0")
    stamps = np.round(np.arange(frames) / fps, 6)  # as rgb.txt writes them: every file gives the same stamp
    writer = None
    if video:
        writer = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    rgb_lines, depth_lines = ["# timestamp filename"], ["# timestamp filename"]
    for k, pose in enumerate(poses):
        rows = None
        if rolling_shutter:  # path index of each row's time: speed path frames per frame period
            rows = np.stack([pose_at(path, k * speed + (r / max(height - 1, 1) - 0.5) * rolling_shutter * fps * speed)
                             for r in range(height)])
        rgb, depth = render_view(scene, cam, pose, distortion=distortion, row_poses=rows)
        bgr = cv2.cvtColor((rgb * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(out / "rgb" / f"{k:06d}.png"), bgr)
        raw = np.clip(np.round(depth * DEPTH_FACTOR), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{k:06d}.png"), raw)
        rgb_lines.append(f"{stamps[k]:.6f} rgb/{k:06d}.png")
        depth_lines.append(f"{stamps[k]:.6f} depth/{k:06d}.png")
        if writer is not None:
            writer.write(bgr)
    if writer is not None:
        writer.release()
    write_text_atomic(out / "rgb.txt", "\n".join(rgb_lines) + "\n")
    write_text_atomic(out / "depth.txt", "\n".join(depth_lines) + "\n")
    write_text_atomic(out / "groundtruth.txt", format_tum_trajectory(stamps, poses))
    write_intrinsics(out / "intrinsics.txt", cam, distortion)
    if video:
        write_intrinsics(out / "video.intrinsics.txt", cam, distortion)
    meta = {"frames": frames, "width": width, "height": height, "seed": seed, "motion": motion, "speed": speed,
            "room": room, "texture": texture, "rolling_shutter": rolling_shutter,
            "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy], "distortion": list(distortion) if distortion else None,
            "path_length_m": path_length(poses), "fps": fps}
    write_text_atomic(out / SCENE_JSON, json.dumps({"generator": GENERATOR, **meta}, indent=2) + "\n")
    return meta


SCENE_JSON = "scene.json"
GENERATOR = "rrto-slam synth"  # scene.json's mark of a folder this generator wrote
_WRITTEN = ("rgb", "depth", "rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.txt", "video.mp4",
            "video.intrinsics.txt", SCENE_JSON)


def _claim_folder(out: Path, overwrite: bool) -> None:
    """Make ``out`` ready for a new sequence: new or empty; with ``overwrite``, a sequence of this generator's with
    nothing else in it is removed first. A folder of anyone else's files is refused, whatever ``overwrite`` says."""
    from rrto_slam.errors import InputError

    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a folder, this is a file")
    if not out.is_dir() or not any(out.iterdir()):
        return
    try:
        ours = json.loads((out / SCENE_JSON).read_text()).get("generator") == GENERATOR
    except (OSError, ValueError, AttributeError):
        ours = False
    others = sorted(q.name for q in out.iterdir() if q.name not in _WRITTEN)
    if not ours or others:
        what = (f"files synth did not write ({', '.join(others[:3])})" if ours
                else "files that are not a sequence synth wrote")
        raise InputError(f"{out}: the folder holds {what}; give --out a new or empty folder")
    if not overwrite:
        raise InputError(f"{out}: holds a synthetic sequence already; pass --overwrite to replace it")
    for name in _WRITTEN:
        q = out / name
        if q.is_dir() and not q.is_symlink():
            shutil.rmtree(q)
        elif q.exists() or q.is_symlink():
            q.unlink()
