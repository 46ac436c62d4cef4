"""Feature landmarks online, in the fixed-lag smoother (monocular input; docs/design.md section 1, step 6).

The photometric tracker of a monocular run holds its scale only through its own map; sparse features seen over
several keyframes hold it by geometry. Each keyframe's SIFT features (the bundle adjustment's detector and matcher,
at ``bundle.width``) are matched with the last ``landmarks.span`` keyframes' and chained into tracks. A track
seen by ``landmarks.min_obs`` keyframes the smoother still holds, under ``landmarks.min_parallax_deg`` of parallax,
is triangulated at the current poses and, where it reprojects within ``landmarks.init_px`` in every view, enters the
smoother as a landmark: a 3D point with a projection factor per observation (Huber, ``landmarks.sigma_px``); a
later keyframe that sees it adds its observation while it is held, where the point reprojects within
``landmarks.gate_px`` of it. A landmark's timestamp is its first observation's: it is marginalised with the first
pose that saw it, so the marginal ties poses only.

The front end keeps the features of the last ``span`` keyframes only, and the tracks that a pose still in the
smoother observes: its memory is bounded whatever the sequence's length.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rrto_slam.backend.bundle import _reprojection, match_pair, triangulate
from rrto_slam.camera import Intrinsics
from rrto_slam.config import BundleConfig, LandmarkConfig


@dataclass
class LandmarkFront:
    """Keyframe features and the tracks they chain into (docs above). ``camera``: the features' image."""

    camera: Intrinsics
    cfg: LandmarkConfig
    features: BundleConfig  # the detector's and matcher's settings (the bundle adjustment's)
    recent: dict = field(default_factory=dict)  # keyframe -> (keypoints (K, 2), descriptors (K, 128)), last span
    pixels: dict = field(default_factory=dict)  # keyframe -> keypoints, while a held pose may need them
    tracks: dict = field(default_factory=dict)  # track -> {keyframe: keypoint}
    track_at: dict = field(default_factory=dict)  # keyframe -> {keypoint: track}, for the recent keyframes
    landmarks: dict = field(default_factory=dict)  # the tracks that entered the smoother -> point at entry
    next_track: int = 0

    @property
    def lens(self) -> list[float]:
        return [self.camera.fx, self.camera.fy, self.camera.cx, self.camera.cy]

    def add(self, k: int, features: tuple[np.ndarray, np.ndarray], keep: int) -> tuple[list[int], dict]:
        """Keyframe k's ``features`` (keypoints, descriptors: :func:`~rrto_slam.backend.bundle.detect`'s), matched
        with the recent keyframes'; returns the tracks frame k extends or starts, and the verified matches of each
        pair ({(j, k): (M, 2) keypoint indices}). ``keep``: how many keyframes back a pose is still held (older
        frames' tracks are forgotten)."""
        uv, des = features
        touched, matches = set(), {}
        mine = self.track_at.setdefault(k, {})
        for j in sorted(self.recent):
            theirs = self.track_at.setdefault(j, {})
            matches[(j, k)] = match_pair(self.recent[j], (uv, des), self.camera, self.features)
            for a, b in matches[(j, k)]:
                a, b = int(a), int(b)
                t = theirs.get(a)
                if t is None:
                    t, self.next_track = self.next_track, self.next_track + 1
                    self.tracks[t] = {j: a}
                    theirs[a] = t
                obs = self.tracks[t]
                if k in obs or mine.get(b, t) != t:
                    continue  # ambiguous: keypoint b already in another track, or the track has one in frame k
                obs[k] = b
                mine[b] = t
                touched.add(t)
        self.recent[k], self.pixels[k] = (uv, des), uv
        for j in [j for j in self.recent if j <= k - self.cfg.span]:
            del self.recent[j]
        oldest = k - keep
        for j in [j for j in self.pixels if j < oldest]:
            del self.pixels[j]
        self.track_at = {j: m for j, m in self.track_at.items() if j in self.recent}
        self.tracks = {t: obs for t, obs in self.tracks.items() if max(obs) >= oldest}
        self.landmarks = {t: x for t, x in self.landmarks.items() if t in self.tracks}
        return sorted(touched), matches

    def observation(self, t: int, k: int) -> np.ndarray:
        return self.pixels[k][self.tracks[t][k]]

    def explains(self, t: int, k: int, pose: np.ndarray) -> bool:
        """Whether landmark t's point (as it entered) reprojects at ``pose`` (world-to-camera) within
        ``landmarks.gate_px`` of its keypoint in keyframe k: a match that jumped to another point does not."""
        return _fits(self.landmarks[t], self.observation(t, k)[None], [pose], self.camera, self.cfg.gate_px, 0.0)

    def candidates(self, touched: list[int], held_from: int, poses: dict[int, np.ndarray]) -> list[tuple]:
        """Tracks of ``touched`` that are not landmarks yet and triangulate well from the held poses (frame >=
        ``held_from``; ``poses``: world-to-camera by keyframe): [(track, point, [(frame, pixel), ...])], the most
        observed first, at most ``max_new``."""
        c = self.cfg
        out = []
        for t in touched:
            if t in self.landmarks:
                continue
            frames = sorted(f for f in self.tracks[t] if f >= held_from and f in self.pixels)
            if len(frames) < c.min_obs:
                continue
            uv = np.stack([self.observation(t, f) for f in frames])
            ps = [poses[f] for f in frames]
            x = triangulate(uv, ps, self.camera)
            if not np.all(np.isfinite(x)) or not _fits(x, uv, ps, self.camera, c.init_px, c.min_parallax_deg):
                continue
            out.append((len(frames), t, x, list(zip(frames, uv))))
        out.sort(key=lambda r: (-r[0], r[1]))
        return [(t, x, obs) for _, t, x, obs in out[:c.max_new]]


def _fits(x: np.ndarray, uv: np.ndarray, poses: list[np.ndarray], camera: Intrinsics, within_px: float,
          parallax_deg: float) -> bool:
    """In front of every camera, reprojected within ``within_px`` everywhere, and seen under ``parallax_deg``."""
    err, z = _reprojection(x, uv, poses, camera)
    if np.any(z <= 1e-6) or np.max(err) > within_px:
        return False
    if parallax_deg <= 0:
        return True
    centres = [-p[:3, :3].T @ p[:3, 3] for p in poses]
    rays = [(x - o) / np.linalg.norm(x - o) for o in centres]
    cos = min(float(np.dot(rays[0], r)) for r in rays[1:])
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= parallax_deg
