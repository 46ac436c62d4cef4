"""Geometric depth for monocular input (docs/design.md section 4, ``geometric``): no sensor, no model weights.

* Initialisation (:func:`initial_depth`): the first reference frame is paired with the first later frame that
  shows enough parallax (not blindly frame 1). Dense optical flow (OpenCV's DIS) both ways, a forward-backward
  check, an essential matrix (MAGSAC++) with OpenCV's cheirality check (``recoverPose``) and per-pixel
  triangulation give frame 0's depth up to scale. The global scale is fixed once, here: the median depth of the
  first reference frame is 1 scene unit; every later depth is measured in the map and poses this creates.
* Later reference frames (:func:`complete_depth`): depth rendered from the global Gaussian model at the committed
  pose where the model covers the pixel, completed elsewhere by triangulation against an earlier frame with the
  tracked relative pose (the kept frame farthest away, if its baseline reaches ``min_baseline`` of the scene
  depth). Triangulations with low parallax, a failed forward-backward check or a point behind either camera are
  masked (depth 0), never guessed; a triangulation whose median depth disagrees with the model's where both
  exist (by more than ``max_scale_disagreement``) is refused whole: its baseline, and so its scale, is wrong.

Pure rotation and a camera that stands still give no baseline: no triangulation is tried (the small translation
tracking reports for a turn on the spot is not trusted to triangulate) and the depth comes from the model alone,
so neither can rescale the scene. A start without parallax in the look-ahead is refused
in favour of the best pair seen; if even that has none, frame 0 gets a constant depth of 1 with a warning (any
depth explains a rotation) and later triangulations grow the scene at that scale.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from rrto_slam.camera import Intrinsics
from rrto_slam.config import GeometricDepthConfig
from rrto_slam.images import gray_u8

log = logging.getLogger(__name__)


@dataclass
class PairGeometry:
    """Frame a's depth from a pair: ``depth`` (H, W), 0 where masked; parallax angle (deg) per pixel."""

    depth: np.ndarray
    parallax_deg: np.ndarray
    valid: np.ndarray

    @property
    def median_parallax(self) -> float:
        return float(np.median(self.parallax_deg[self.valid])) if self.valid.any() else 0.0


def dense_flow(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
    """(H, W, 2) optical flow from a to b in pixels: OpenCV's DIS down to full resolution (8 px patches every 3 px,
    25 descent and 10 variational iterations). Triangulated with the exact pose, the synthetic pair (0, 5) at
    160x120 gets 0.9 % median depth error from it against 4.3 % from the medium preset, at 18 ms per flow
    (``python tools/bench_monocular.py pair``)."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(0)
    dis.setPatchSize(8)
    dis.setPatchStride(3)
    dis.setGradientDescentIterations(25)
    dis.setVariationalRefinementIterations(10)
    return dis.calc(gray_u8(rgb_a), gray_u8(rgb_b), None)


def forward_backward_mask(fw: np.ndarray, bw: np.ndarray, tol_px: float) -> np.ndarray:
    """Pixels of a whose flow to b, followed back by b's flow to a, returns within ``tol_px`` and stays inside."""
    h, w = fw.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    mx, my = xs + fw[..., 0], ys + fw[..., 1]
    back = cv2.remap(bw, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    err = np.hypot(fw[..., 0] + back[..., 0], fw[..., 1] + back[..., 1])
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return inside & np.isfinite(err) & (err < tol_px)


def triangulate_flow(flow: np.ndarray, mask: np.ndarray, cam: Intrinsics, delta: np.ndarray,
                     min_parallax_deg: float) -> PairGeometry:
    """Depth of frame a from its flow to b and the relative pose ``delta`` (4, 4), world-to-camera convention
    ``X_b = R X_a + t``. Per pixel, the z along a's ray that best meets b's ray (least squares on the cross
    product); masked where the rays are nearly parallel, the point is behind a camera, or outside ``mask``."""
    h, w = flow.shape[:2]
    kinv = np.linalg.inv(cam.K)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    ray_a = np.stack([xs, ys, np.ones_like(xs)], -1) @ kinv.T
    ray_b = np.stack([xs + flow[..., 0], ys + flow[..., 1], np.ones_like(xs)], -1) @ kinv.T
    rot, t = delta[:3, :3], delta[:3, 3]
    a_dir = ray_a @ rot.T  # a's ray in b's frame
    lhs = np.cross(ray_b, a_dir)  # ray_b x (R ray_a z + t) = 0  ->  lhs z = -ray_b x t
    rhs = -np.cross(ray_b, np.broadcast_to(t, ray_b.shape))
    denom = (lhs * lhs).sum(-1)
    z = np.where(denom > 1e-18, (lhs * rhs).sum(-1) / np.maximum(denom, 1e-18), 0.0)
    point_a = ray_a * z[..., None]
    centre_b = -rot.T @ t  # b's centre in a's frame
    v_b = point_a - centre_b
    cosang = (point_a * v_b).sum(-1) / np.maximum(np.linalg.norm(point_a, axis=-1) * np.linalg.norm(v_b, axis=-1),
                                                   1e-18)
    angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    z_b = (point_a @ rot.T + t)[..., 2]
    valid = mask & (z > 0) & (z_b > 0) & (angle >= min_parallax_deg) & np.isfinite(z)
    return PairGeometry(np.where(valid, z, 0.0).astype(np.float32), angle.astype(np.float32), valid)


def essential_pose(flow: np.ndarray, mask: np.ndarray, cam: Intrinsics, ransac_px: float,
                   rng: np.random.Generator, max_points: int = 4000) -> np.ndarray | None:
    """Relative pose a->b (unit translation) from flow correspondences: essential matrix by robust estimation
    (OpenCV's MAGSAC++; plain RANSAC flips between the near-degenerate solutions a small baseline allows: on the
    synthetic pair (0, 5) its translation direction was off by 4.3 to 85 degrees depending on the threshold,
    MAGSAC++'s by 0.6 at every threshold; ``python tools/bench_monocular.py pair``), then ``recoverPose``'s
    cheirality check. None when too few correspondences survive."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 50:
        return None
    if len(xs) > max_points:
        pick = rng.choice(len(xs), max_points, replace=False)
        ys, xs = ys[pick], xs[pick]
    pa = np.stack([xs, ys], -1).astype(np.float64)
    pb = pa + flow[ys, xs].astype(np.float64)
    k = cam.K
    e, inl = cv2.findEssentialMat(pa, pb, k, method=cv2.USAC_MAGSAC, prob=0.999, threshold=ransac_px)
    if e is None or e.shape != (3, 3):
        return None
    n_good, rot, t, _ = cv2.recoverPose(e, pa, pb, k, mask=inl)
    if n_good < 30:
        return None
    delta = np.eye(4)
    delta[:3, :3], delta[:3, 3] = rot, t.ravel() / max(np.linalg.norm(t), 1e-12)
    return delta


@dataclass
class InitialPair:
    partner: int  # position (in the tracked sequence) of the frame paired with frame 0
    depth: np.ndarray  # frame 0's depth, median 1 over valid pixels, 0 where masked
    median_parallax_deg: float
    valid_fraction: float


def initial_depth(first: np.ndarray, candidates, cam: Intrinsics, cfg: GeometricDepthConfig,
                  seed: int = 0) -> InitialPair:
    """Frame 0's depth from the first of ``candidates`` ((position, rgb) pairs, in order) with enough parallax.

    Candidates are tried in order; the first whose median triangulation angle reaches ``init_min_parallax_deg``
    over at least ``min_valid_fraction`` of the pixels is taken; otherwise the one with the largest angle; a look-ahead
    without any parallax (a rotating or static camera) gives a constant depth of 1 with a warning.
    """
    rng = np.random.default_rng(seed)
    # both thresholds in pixels of a ``px_width``-wide image (Intrinsics.pixels_of_width)
    check_px, ransac_px = (cam.pixels_of_width(v, cfg.px_width) for v in (cfg.flow_check_px, cfg.ransac_px))
    best = None
    for position, rgb in candidates:
        fw, bw = dense_flow(first, rgb), dense_flow(rgb, first)
        mask = forward_backward_mask(fw, bw, check_px)
        delta = essential_pose(fw, mask, cam, ransac_px, rng)
        if delta is None:
            continue
        geo = triangulate_flow(fw, mask, cam, delta, cfg.min_parallax_deg)
        frac = float(geo.valid.mean())
        score = geo.median_parallax if frac >= cfg.min_valid_fraction else 0.0
        log.debug("initial pair (0, %d): median parallax %.2f deg over %.0f %% of the pixels", position,
                  geo.median_parallax, 100 * frac)
        if best is None or score > best[0]:
            best = (score, position, geo, frac)
        if score >= cfg.init_min_parallax_deg:
            break
    if best is None or best[0] <= 0:
        log.warning("no parallax in the first %d frames (a rotating or static camera): frame 0 starts with a "
                    "constant depth of 1 and the scene grows from later triangulations", cfg.init_max_frames)
        return InitialPair(0, np.ones(first.shape[:2], np.float32), 0.0, 0.0)
    score, position, geo, frac = best
    if score < cfg.init_min_parallax_deg:
        log.warning("the initial pair (0, %d) has only %.2f deg of median parallax (wanted %.2f): its depth is "
                    "noisy", position, score, cfg.init_min_parallax_deg)
    depth = geo.depth / np.median(geo.depth[geo.valid])  # the global scale, fixed once
    return InitialPair(position, depth.astype(np.float32), score, frac)


def complete_depth(rendered: np.ndarray | None, alpha: np.ndarray | None, rgb: np.ndarray,
                   earlier_rgb: np.ndarray | None, delta_to_earlier: np.ndarray | None, cam: Intrinsics,
                   cfg: GeometricDepthConfig) -> tuple[np.ndarray, dict]:
    """Depth (H, W) of a committed frame: the model's rendered depth where it covers the pixel (alpha at least
    ``coverage_alpha``), triangulation against ``earlier_rgb`` (relative pose ``delta_to_earlier``, this frame to
    the earlier one, world-to-camera convention) elsewhere, 0 where neither is reliable. Without an earlier frame
    (no baseline to triangulate over) only the model's depth is used. Returns the depth and the fractions of
    pixels from each."""
    h, w = rgb.shape[:2]
    out = np.zeros((h, w), np.float32)
    covered = np.zeros((h, w), bool)
    if rendered is not None:
        covered = model_coverage(rendered, alpha, cfg.coverage_alpha)
        out[covered] = rendered[covered]
    tri_frac, agreement = 0.0, None
    if earlier_rgb is not None and not covered.all():
        fw, bw = dense_flow(rgb, earlier_rgb), dense_flow(earlier_rgb, rgb)
        mask = forward_backward_mask(fw, bw, cam.pixels_of_width(cfg.flow_check_px, cfg.px_width))
        geo = triangulate_flow(fw, mask, cam, delta_to_earlier, cfg.min_parallax_deg)
        # Where the model covers the pixel too, the two depths must agree: a wrong tracked baseline (the small
        # translation reported for a turn on the spot) triangulates at the wrong scale and is refused whole.
        agreement = median_ratio(rendered, geo.depth, covered & geo.valid, cfg.min_overlap)
        if agreement is None or abs(agreement - 1.0) <= cfg.max_scale_disagreement:
            use = geo.valid & ~covered
            out[use] = geo.depth[use]
            tri_frac = float(use.mean())
    return out, {"rendered": float(covered.mean()), "triangulated": tri_frac, "agreement": agreement}


def model_coverage(rendered: np.ndarray, alpha: np.ndarray, coverage_alpha: float) -> np.ndarray:
    """Pixels whose rendered depth the model vouches for: alpha at least ``coverage_alpha``, finite, positive."""
    return (alpha >= coverage_alpha) & np.isfinite(rendered) & (rendered > 0)


def median_ratio(rendered: np.ndarray, depth: np.ndarray, both: np.ndarray, min_overlap: int) -> float | None:
    """Median of rendered / depth over the pixels ``both``; None when fewer than ``min_overlap`` of them."""
    if both.sum() < min_overlap:
        return None
    return float(np.median(rendered[both] / depth[both]))
