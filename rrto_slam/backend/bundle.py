"""Global bundle adjustment over the tracked frames of a monocular run, once the last frame is tracked.

A monocular tracker holds its scale only through its own map: the depth of every new reference frame is the
model's, rendered at a pose that was itself tracked against that model, so the scale can slide a little with every
frame and never come back. Sparse feature tracks do not slide: a point seen in many frames ties all of them to
one 3D position. After tracking, SIFT features of every tracked frame (at ``bundle.width``, 640 pixels at most by
default) are matched to the next ``bundle.span`` frames (Lowe's ratio and a mutual nearest-neighbour check),
verified pair by pair with an essential matrix (OpenCV), and chained into tracks. Each track is triangulated from
the tracked poses, and Levenberg-Marquardt solves (GTSAM) move poses and points together: a projection factor
(Huber, in pixels) per observation, and the tracked transitions as between factors whose rotation information is
scaled by c_k as in the smoother and whose translation is loose (it carries the drift being removed: it only keeps
a frame no track reaches from moving freely). Observations a solve cannot explain leave; every track is then
triangulated again at the refined poses and solved again. The gauge: the first pose is fixed, and the distance
from it to the farthest pose keeps the tracked value (one range factor), so the output is in the tracker's scene
units and ``eval``'s Sim(3) is still the only scale it needs.

A frame that sees fewer than ``bundle.min_frame_tracks`` usable tracks does not veto the stage: its observations
leave the solve and its pose is chained from its nearest solved neighbour with the tracked transition between them
(as COLMAP leaves an image it cannot register out of its model). Too few tracks overall, or half the frames or
more chained: the tracked poses stand. No COLMAP function runs here: COLMAP is the baseline of
``compare --with-colmap`` (:mod:`rrto_slam.colmap_baseline`), never a part of ``track``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import gtsam
import numpy as np

from rrto_slam.backend.factor_graph import pose3
from rrto_slam.camera import Intrinsics
from rrto_slam.config import BundleConfig
from rrto_slam.images import gray_u8
from rrto_slam.stopping import stop_point

log = logging.getLogger(__name__)


@dataclass
class BundleResult:
    """Refined world-to-camera poses (one per input pose) and what the solve saw."""

    poses: list[np.ndarray]
    depth_scales: np.ndarray  # (n,) per frame: median ratio of its tracks' camera depths after / before the solve
    tracks: int  # triangulated tracks that entered the solve
    observations: int
    rmse_px_before: float  # reprojection RMSE of the kept observations at the poses the solve started from
    rmse_px_after: float
    seconds: float
    camera: dict  # the camera the solution holds: fx, fy, cx, cy, k1, k2 (refined with ``bundle.intrinsics``)
    intrinsics: str = "fixed"  # what the solve did with the camera (``bundle.intrinsics`` resolved)
    observed: int = 0  # observations in all the tracks
    chained: list[int] | None = None  # frames too few tracks reach, chained from a solved neighbour

    def summary(self) -> dict:
        return {"tracks": self.tracks, "observations": self.observations, "intrinsics": self.intrinsics,
                "observed": self.observed, "chained": list(self.chained or []),
                "rmse_px_before": round(self.rmse_px_before, 3), "rmse_px_after": round(self.rmse_px_after, 3),
                "seconds": round(self.seconds, 2), "camera": {k: round(v, 6) for k, v in self.camera.items()}}


def detect(images, cfg: BundleConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """SIFT keypoints (K, 2) in OpenCV pixel coordinates and descriptors (K, 128) of each (H, W, 3) image of the
    iterable ``images`` (read once: only the features are kept). With ``cfg.root_sift`` the descriptors are
    RootSIFT's (L1-normalised, square-rooted: Arandjelovic and Zisserman 2012, as COLMAP normalises them), whose
    Euclidean distance is the Hellinger kernel's."""
    sift = cv2.SIFT_create(nfeatures=cfg.max_features, contrastThreshold=cfg.contrast_threshold)
    out = []
    for rgb in images:
        stop_point()
        kp, des = sift.detectAndCompute(gray_u8(rgb), None)
        uv = np.array([k.pt for k in kp], np.float64).reshape(-1, 2)
        des = des if des is not None else np.zeros((0, 128), np.float32)
        if cfg.root_sift and len(des):
            des = np.sqrt(des / np.maximum(des.sum(1, keepdims=True), 1e-12)).astype(np.float32)
        out.append((uv, des))
    return out


def match_pair(a, b, camera: Intrinsics, cfg: BundleConfig) -> np.ndarray:
    """(M, 2) keypoint indices (in a, in b): ratio-test matches (with ``cfg.mutual``, only those that are each
    other's nearest neighbour both ways) that an essential matrix keeps."""
    stop_point()
    (uv_a, des_a), (uv_b, des_b) = a, b
    if len(uv_a) < 8 or len(uv_b) < 8:
        return np.zeros((0, 2), np.int64)
    pairs = nearest_pairs(des_a, des_b, cfg.ratio, cfg.mutual)
    if len(pairs) < cfg.min_matches:
        return np.zeros((0, 2), np.int64)
    cv2.setRNGSeed(0)
    _, mask = cv2.findEssentialMat(uv_a[pairs[:, 0]], uv_b[pairs[:, 1]], camera.K, method=cv2.USAC_MAGSAC,
                                   prob=0.999, threshold=cfg.verify_px)
    if mask is None:
        return np.zeros((0, 2), np.int64)
    kept = pairs[mask.ravel().astype(bool)]
    return kept if len(kept) >= cfg.min_matches else np.zeros((0, 2), np.int64)


def nearest_pairs(des_a: np.ndarray, des_b: np.ndarray, ratio: float, mutual: bool) -> np.ndarray:
    """(M, 2) indices (in a, in b) of each descriptor of ``des_a``'s nearest neighbour in ``des_b`` (Euclidean)
    where it is nearer than ``ratio`` times the second nearest (Lowe's test), and with ``mutual`` where it is that
    neighbour's nearest in ``des_a`` too. One matrix product gives both directions."""
    import torch

    a, b = torch.from_numpy(np.ascontiguousarray(des_a, np.float32)), torch.from_numpy(np.ascontiguousarray(
        des_b, np.float32))
    d2 = ((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)).clamp_min_(0.0)
    best, index = torch.topk(d2, 2, dim=1, largest=False)
    keep = best[:, 0].sqrt() < ratio * best[:, 1].sqrt()
    if mutual:
        keep &= d2.t().contiguous().argmin(1)[index[:, 0]] == torch.arange(len(a), device=a.device)
    rows = torch.nonzero(keep).ravel()
    return torch.stack([rows, index[rows, 0]], 1).numpy().astype(np.int64).reshape(-1, 2)


def match_partners(n: int, cfg: BundleConfig) -> list[tuple[int, int]]:
    """The frame pairs matched: each frame with the next ``cfg.span``, and with ``cfg.quadratic`` also with the
    frames ``2^m`` ahead beyond that (COLMAP's sequential matcher's quadratic overlap): the long pairs give the
    long tracks, seen under wide parallax, that hold the scale over the whole sequence."""
    pairs = set()
    for i in range(n):
        ahead = set(range(1, cfg.span + 1))
        if cfg.quadratic:
            ahead |= {2**m for m in range(1, n.bit_length() + 1) if 2**m > cfg.span}
        pairs |= {(i, i + d) for d in ahead if i + d < n}
    return sorted(pairs)


def find_matches(images, camera: Intrinsics, cfg: BundleConfig, features: dict | None = None,
                 matches: dict | None = None, n: int | None = None):
    """SIFT keypoints of each of n frames and the verified matches of the pairs :func:`match_partners` gives.
    ``features`` ({frame: :func:`detect`'s (keypoints, descriptors)}) and ``matches`` ({(i, j): pairs}) are those
    found already (during tracking); ``images`` yields the images of the other frames, in order (every frame's
    without them); ``n``: how many frames (None: as many as ``images`` yields). Returns (keypoints (K_i, 2) per
    frame, {(i, j): (M, 2) keypoint indices})."""
    features, matches = features or {}, matches or {}
    images, found = iter(images), []
    while n is None or len(found) < n:
        if len(found) in features:
            found.append(features[len(found)])
            continue
        rgb = next(images, None)
        if rgb is None:
            break
        found.append(detect([rgb], cfg)[0])
    pairs = {(i, j): matches[(i, j)] if (i, j) in matches else match_pair(found[i], found[j], camera, cfg)
             for i, j in match_partners(len(found), cfg)}
    return [uv for uv, _ in found], pairs


def build_tracks(keypoints, matches, cfg: BundleConfig) -> list[list[tuple[int, int]]]:
    """Chain pairwise matches ({(i, j): (M, 2) keypoint indices}) into tracks [(frame, keypoint), ...] seen in at
    least ``cfg.min_track`` frames, one observation per frame (a track holding two keypoints of a frame is
    ambiguous and dropped)."""
    offsets = np.cumsum([0] + [len(uv) for uv in keypoints])
    parent = np.arange(offsets[-1])

    def find(x):
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    for (i, j), pairs in sorted(matches.items()):
        for a, b in pairs:
            ra, rb = find(offsets[i] + a), find(offsets[j] + b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[tuple[int, int]]] = {}
    frame_of = np.searchsorted(offsets, np.arange(offsets[-1]), side="right") - 1
    for g in range(offsets[-1]):
        groups.setdefault(find(g), []).append((int(frame_of[g]), int(g - offsets[frame_of[g]])))
    tracks = []
    for obs in groups.values():
        frames = [f for f, _ in obs]
        if len(obs) >= cfg.min_track and len(set(frames)) == len(frames):
            tracks.append(sorted(obs))
    return tracks


def triangulate(uv: np.ndarray, poses: list[np.ndarray], camera) -> np.ndarray:
    """Linear (DLT) triangulation of one point from (n, 2) pixels seen at n world-to-camera poses; ``camera`` an
    Intrinsics or the solve's lens parameters [fx, fy, cx, cy, k1, k2]."""
    fx, fy, cx, cy, k1, k2 = _lens(camera)
    xy = (np.asarray(uv, np.float64) - [cx, cy]) / [fx, fy]
    distorted = xy.copy()
    for _ in range(10 if (k1 or k2) else 0):  # undo the radial term by fixed-point iteration
        r2 = (xy**2).sum(1, keepdims=True)
        xy = distorted / (1.0 + k1 * r2 + k2 * r2 * r2)
    rows = []
    for (x, y), p in zip(xy, poses):
        rows.append(x * p[2] - p[0])
        rows.append(y * p[2] - p[1])
    _, _, vt = np.linalg.svd(np.asarray(rows))
    h = vt[-1]
    return h[:3] / h[3] if abs(h[3]) > 1e-12 else np.full(3, np.nan)


def _lens(camera) -> tuple:
    if isinstance(camera, Intrinsics):
        return camera.fx, camera.fy, camera.cx, camera.cy, 0.0, 0.0
    return tuple(float(v) for v in camera)


def _reprojection(point: np.ndarray, uv: np.ndarray, poses: list[np.ndarray], camera):
    """Per-observation pixel error and camera depth of ``point``; ``camera`` an Intrinsics or the solve's lens
    parameters [fx, fy, cx, cy, k1, k2] (radial distortion of the normalised coordinates, as GTSAM's Cal3DS2)."""
    fx, fy, cx, cy, k1, k2 = _lens(camera)
    cam = np.stack([p[:3, :3] @ point + p[:3, 3] for p in poses])
    z = cam[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    x, y = cam[:, 0] / safe, cam[:, 1] / safe
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    proj = np.stack([fx * x * radial + cx, fy * y * radial + cy], 1)
    return np.linalg.norm(proj - uv, axis=1), z


def bundle_adjust(images, poses: list[np.ndarray], camera: Intrinsics, confidences: list[float | None],
                  cfg: BundleConfig, camera_guessed: bool = False, features: dict | None = None,
                  matches: dict | None = None) -> BundleResult | None:
    """Refine world-to-camera ``poses`` (one per image of the iterable ``images``, at ``camera``'s size) with
    feature tracks. ``features`` and ``matches``: what was found during tracking (:func:`find_matches`); ``images``
    then yields only the images of the frames ``features`` lacks.

    ``confidences[k]``: c_k of the transition into pose k+1 (``None`` where it was not measured). Returns
    ``None`` where too few tracks survive to constrain the trajectory (the tracked poses then stand).
    ``camera_guessed``: ``camera`` is a field-of-view guess, not a calibration; with ``cfg.intrinsics`` null the
    solve then refines its focal length (as COLMAP does for an uncalibrated camera), else holds it.
    """
    import time

    t0 = time.perf_counter()
    cfg = replace(cfg, intrinsics=camera_mode(cfg, camera_guessed))
    n = len(poses)
    if n < 3:
        return None
    keypoints, matches = find_matches(images, camera, cfg, features, matches, n)
    if len(keypoints) != n:
        raise ValueError(f"{len(keypoints)} images for {n} poses")
    tracks = build_tracks(keypoints, matches, cfg)
    observed = sum(len(obs) for obs in tracks)
    solved = _adjust_from([np.linalg.inv(p) for p in poses], tracks, keypoints, camera, confidences, cfg)
    if solved is None:
        return None
    kept, c2w, points, lens, before, chained = solved
    refined = [np.linalg.inv(c) for c in c2w]
    after = [_reprojection(x, uv, [refined[f] for f, _ in obs], lens)[0] for (obs, uv, _), x in zip(kept, points)]
    rms = lambda e: float(np.sqrt(np.mean(np.concatenate(e) ** 2)))  # noqa: E731
    out = BundleResult(refined, _depth_scales(kept, points, poses, camera, refined), len(kept),
                       sum(len(obs) for obs, _, _ in kept), rms(before), rms(after), time.perf_counter() - t0,
                       dict(zip(("fx", "fy", "cx", "cy", "k1", "k2"), (float(v) for v in lens))), cfg.intrinsics,
                       observed, chained)
    log.info("bundle adjustment: %d tracks, %d observations, reprojection RMSE %.2f -> %.2f px, %d frames chained, "
             "%.1f s", out.tracks, out.observations, out.rmse_px_before, out.rmse_px_after, len(chained), out.seconds)
    return out


def _adjust_from(c2w: list[np.ndarray], tracks, keypoints, camera: Intrinsics, confidences, cfg: BundleConfig):
    """The solve cycles from the camera-to-world poses ``c2w``: (tracks kept, poses, points, lens parameters,
    the kept observations' reprojection errors at the start, the frames chained), or None where too few tracks
    triangulate at them or no more than half the frames see ``cfg.min_frame_tracks`` of them."""
    n = len(c2w)
    lens = np.array([camera.fx, camera.fy, camera.cx, camera.cy, 0.0, 0.0])
    tracked = [np.asarray(c, np.float64) for c in c2w]
    w2c = [np.linalg.inv(c) for c in c2w]
    kept = _usable(tracks, keypoints, w2c, lens, cfg)
    per_frame = np.bincount([f for obs, _, _ in kept for f, _ in obs], minlength=n)
    weak = set(np.flatnonzero(per_frame < cfg.min_frame_tracks).tolist())
    if weak:  # their observations leave; the tracks are triangulated again without them
        tracks = [t for t in ([o for o in obs if o[0] not in weak] for obs in tracks) if len(t) >= cfg.min_track]
        kept = _usable(tracks, keypoints, w2c, lens, cfg)
    if len(kept) < cfg.min_tracks or 2 * len(weak) >= n:
        log.warning("bundle adjustment: %d usable tracks, %d of %d frames see %d or more; no solve (the tracked "
                    "poses stand)", len(kept), n - len(weak), n, cfg.min_frame_tracks)
        return None
    log.info("bundle adjustment: %d usable tracks, %d to %d per solved frame, %d frames with fewer than %d chained",
             len(kept), per_frame[per_frame >= cfg.min_frame_tracks].min(), per_frame.max(), len(weak),
             cfg.min_frame_tracks)
    before = [_reprojection(x, uv, [w2c[f] for f, _ in obs], camera)[0] for obs, uv, x in kept]
    for cycle in range(cfg.retriangulations + 1):
        if cycle:  # every track again, triangulated at the refined poses (COLMAP's re-triangulation)
            kept = _usable(tracks, keypoints, [np.linalg.inv(c) for c in c2w], lens, cfg)
        kept, c2w, points, lens = solve_rounds(_spread(kept, cfg) if cycle < cfg.retriangulations else kept, c2w,
                                               lens, confidences, cfg)
    return kept, _chain(c2w, tracked, weak), points, lens, before, sorted(weak)


def _spread(kept: list, cfg: BundleConfig) -> list:
    """At most ``cfg.first_tracks`` of ``kept`` (0: all), evenly spread over the list (tracks in the order of their
    first frame, so over the sequence)."""
    if not cfg.first_tracks or len(kept) <= cfg.first_tracks:
        return kept
    return [kept[i] for i in np.linspace(0, len(kept) - 1, cfg.first_tracks).round().astype(int)]


def _chain(c2w: list[np.ndarray], tracked: list[np.ndarray], weak: set[int]) -> list[np.ndarray]:
    """Camera-to-world ``c2w`` with each frame of ``weak`` put at its nearest solved frame's pose composed with the
    tracked transition between the two (the earlier one on a tie)."""
    solved = [k for k in range(len(c2w)) if k not in weak]
    out = list(c2w)
    for k in sorted(weak):
        m = min(solved, key=lambda j: (abs(j - k), j))
        out[k] = c2w[m] @ np.linalg.inv(tracked[m]) @ tracked[k]
    return out


def camera_mode(cfg: BundleConfig, camera_guessed: bool) -> str:
    """``cfg.intrinsics`` resolved: as set, or where null ``focal`` for a guessed camera and ``fixed`` for a given
    one. A focal length is refined where it is a guess: a video's features fix it to a few per cent, where a
    field-of-view guess can be off by a third; a calibration is held, since one video's features can pull it off
    (forward motion leaves focal length and depth nearly interchangeable)."""
    if cfg.intrinsics is not None:
        return cfg.intrinsics
    return "focal" if camera_guessed else "fixed"


def _usable(tracks, keypoints, poses, lens, cfg: BundleConfig) -> list:
    """(observations, pixels, point) of each track that triangulates at ``poses``: in front of every camera, median
    reprojection error within ``cfg.init_px``, seen under at least ``cfg.min_parallax_deg``."""
    fx, fy, cx, cy, k1, k2 = _lens(lens)
    pose_array = np.asarray(poses, np.float64)
    centres = -np.einsum("nji,nj->ni", pose_array[:, :3, :3], pose_array[:, :3, 3])  # -R^T t per pose
    by_length: dict[int, list[int]] = {}
    for t, obs in enumerate(tracks):
        by_length.setdefault(len(obs), []).append(t)
    found: dict[int, tuple] = {}
    for length, members in by_length.items():  # the tracks of one length at once: :func:`triangulate` batched
        frames = np.array([[f for f, _ in tracks[t]] for t in members])  # (G, L)
        uv = np.array([[keypoints[f][i] for f, i in tracks[t]] for t in members], np.float64)  # (G, L, 2)
        xy = (uv - [cx, cy]) / [fx, fy]
        distorted = xy.copy()
        for _ in range(10 if (k1 or k2) else 0):
            r2 = (xy**2).sum(-1, keepdims=True)
            xy = distorted / (1.0 + k1 * r2 + k2 * r2 * r2)
        p = pose_array[frames]  # (G, L, 4, 4)
        rows = np.stack([xy[..., :1] * p[:, :, 2] - p[:, :, 0], xy[..., 1:] * p[:, :, 2] - p[:, :, 1]], 2)
        _, _, vt = np.linalg.svd(rows.reshape(len(members), 2 * length, 4))
        h = vt[:, -1]
        ok = np.abs(h[:, 3]) > 1e-12
        x = np.where(ok[:, None], h[:, :3] / np.where(ok, h[:, 3], 1.0)[:, None], np.nan)  # (G, 3)
        cam = np.einsum("glij,gj->gli", p[:, :, :3, :3], x) + p[:, :, :3, 3]
        z = cam[..., 2]
        safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
        u, v = cam[..., 0] / safe, cam[..., 1] / safe
        r2 = u * u + v * v
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        err = np.hypot(fx * u * radial + cx - uv[..., 0], fy * v * radial + cy - uv[..., 1])
        rays = x[:, None, :] - centres[frames]
        rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
        cosine = np.einsum("gai,gbi->gab", rays, rays).reshape(len(members), -1).min(1)
        parallax = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        good = (np.isfinite(x).all(1) & ~(z <= 0).any(1) & ~(np.median(err, axis=1) > cfg.init_px)
                & ~(parallax < cfg.min_parallax_deg))
        for g in np.flatnonzero(good):
            found[members[g]] = (tracks[members[g]], uv[g], x[g])
    return [found[t] for t in sorted(found)]


def solve_rounds(kept, c2w, lens: np.ndarray, confidences, cfg: BundleConfig):
    """``cfg.rounds`` solves from the tracks' points (``kept``: (observations, pixels, point)) and camera-to-world
    ``c2w``; before each but the first, the observations the last solution cannot explain leave (COLMAP's rule).
    Returns the tracks kept, the poses, the points and the lens parameters. A null ``cfg.intrinsics`` holds the
    camera (resolve it with :func:`camera_mode` for a guessed one)."""
    points = [x for _, _, x in kept]
    for round_ in range(cfg.rounds):
        stop_point()
        c2w, points, lens = _solve(kept, c2w, points, lens, confidences, cfg)
        if round_ + 1 < cfg.rounds:
            kept, points = _drop_outliers(kept, points, c2w, lens, cfg)
    return kept, c2w, points, lens


def _x(k: int) -> int:
    return gtsam.symbol("x", k)


def _l(j: int) -> int:
    return gtsam.symbol("l", j)


def _solve(kept, c2w, points, lens: np.ndarray, confidences, cfg: BundleConfig):
    """One Levenberg-Marquardt solve over poses (camera-to-world), points and, with ``cfg.intrinsics`` ``focal`` or
    ``radial``, the camera, from the given values. ``lens``: [fx, fy, cx, cy, k1, k2]."""
    n = len(c2w)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(_x(k), pose3(c2w[k]))
    graph.add(gtsam.PriorFactorPose3(_x(0), pose3(c2w[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    far = int(np.argmax([np.linalg.norm(c[:3, 3] - c2w[0][:3, 3]) for c in c2w]))
    dist = float(np.linalg.norm(c2w[far][:3, 3] - c2w[0][:3, 3]))
    if far > 0 and dist > 0:
        graph.add(gtsam.RangeFactorPose3(_x(0), _x(far), dist, gtsam.noiseModel.Isotropic.Sigma(1, 1e-4 * dist)))
    for k in range(n - 1):
        c = confidences[k] if k < len(confidences) and confidences[k] is not None else 0.0
        sig_r = cfg.rotation_sigma / np.sqrt(max(c, cfg.min_confidence))
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sig_r] * 3 + [cfg.translation_sigma] * 3))
        # the translation sigma is loose: where tracks reach a frame they alone decide where it is
        graph.add(gtsam.BetweenFactorPose3(_x(k), _x(k + 1), pose3(np.linalg.inv(c2w[k]) @ c2w[k + 1]), noise))
    pix = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_px),
                                         gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    fx, fy, cx, cy, k1, k2 = lens
    key = gtsam.symbol("K", 0)
    refine = cfg.intrinsics not in (None, "fixed")  # null: a camera nobody resolved is held
    if not refine:
        cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
        factor = lambda p, f, j: gtsam.GenericProjectionFactorCal3_S2(p, pix, _x(f), _l(j), cal)  # noqa: E731
    else:
        # one focal length (and k1, k2) free under a weak prior at the given camera (GTSAM's Cal3Bundler: square
        # pixels, the principal point held); the features of one video barely see the rest
        cal = gtsam.Cal3Bundler(0.5 * (fx + fy), k1, k2, cx, cy)
        radial = cfg.radial_sigma if cfg.intrinsics == "radial" else 1e-6  # "held": tight, not singular
        sigmas = np.array([cfg.focal_sigma * cal.fx(), radial, radial])
        values.insert(key, cal)
        graph.add(gtsam.PriorFactorCal3Bundler(key, cal, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        factor = lambda p, f, j: gtsam.GeneralSFMFactor2Cal3Bundler(p, pix, _x(f), _l(j), key)  # noqa: E731
    for j, ((obs, uv, _), x) in enumerate(zip(kept, points)):
        values.insert(_l(j), gtsam.Point3(*x))
        for (f, _), p in zip(obs, uv):
            graph.add(factor(gtsam.Point2(*p), f, j))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.iterations)
    # damping scaled by the Hessian's diagonal (Marquardt's, as Ceres and so COLMAP use it): with GTSAM's default,
    # lambda times the identity, poses, points and the focal length of very different scales made the solve from a
    # poor tracked start give up at its first iteration, raising the error at every lambda (a 40-degree synthetic
    # video, `python tools/bench_selfcal.py --fov 40`: 0.28 m ATE without this, 0.0052 m with it)
    params.setDiagonalDamping(True)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    if refine:
        k = result.atCal3Bundler(key)
        lens = np.array([k.fx(), k.fx(), cx, cy, k.k1(), k.k2()])
    return ([result.atPose3(_x(k)).matrix() for k in range(n)],
            [np.asarray(result.atPoint3(_l(j))) for j in range(len(kept))], lens)


def _drop_outliers(kept, points, c2w, camera, cfg: BundleConfig):
    """Observations reprojecting more than ``cfg.outlier_px`` off leave their track; a track left with fewer than
    ``cfg.min_track`` observations leaves the solve."""
    w2c = [np.linalg.inv(c) for c in c2w]
    out, out_points = [], []
    for (obs, uv, _), x in zip(kept, points):
        err, z = _reprojection(x, uv, [w2c[f] for f, _ in obs], camera)
        good = (err <= cfg.outlier_px) & (z > 0)
        if good.sum() >= cfg.min_track:
            out.append(([o for o, g in zip(obs, good) if g], uv[good], x))
            out_points.append(x)
    return out, out_points


def _depth_scales(kept, points, poses, camera: Intrinsics, refined) -> np.ndarray:
    """Per frame, the median over its tracks of (camera depth in the solution) / (camera depth of the same track
    triangulated at the tracked poses, where the map put it); frames no track reaches take the value interpolated
    between their neighbours'."""
    ratios: dict[int, list[float]] = {}
    for (obs, uv, _), x1 in zip(kept, points):
        x0 = triangulate(uv, [poses[f] for f, _ in obs], camera)
        for f, _ in obs:
            z0 = poses[f][2, :3] @ x0 + poses[f][2, 3]
            z1 = refined[f][2, :3] @ x1 + refined[f][2, 3]
            if z0 > 0 and z1 > 0:
                ratios.setdefault(f, []).append(z1 / z0)
    frames = sorted(ratios)
    if not frames:
        return np.ones(len(poses))
    return np.interp(np.arange(len(poses)), frames, [float(np.median(ratios[f])) for f in frames])
