"""Loop closure: a return to a place seen long before corrects the whole trajectory (docs/design.md section 1,
step 7).

The fixed-lag smoother corrects a pose only while it is in the window; what leaves it is never moved again, so
drift accumulates. Each keyframe (RGB-D input, the variants with the factor graph, ``loops.enabled``) is looked up
among the keyframes at least ``loops.min_gap`` before it:

1. **place recognition**: a small blurred grey thumbnail of each keyframe, zero-mean and of unit norm (the "small
   blurry image" of PTAM's relocaliser: no vocabulary, no downloaded weights); the ``loops.candidates`` older
   keyframes whose thumbnail correlates best, above ``loops.min_similarity``, are candidates;
2. **geometric check**: ORB matches between the candidate and the keyframe, lifted by the candidate's depth, and
   PnP-RANSAC (the sparse-feature start's :func:`~rrto_slam.tracking.feature_delta`), at least
   ``loops.min_inliers`` inliers; the best candidate goes on;
3. **photometric check**, this project's own: the keyframe tracked against the candidate's local model from the PnP
   pose (forward), the candidate against the keyframe's local model from its inverse (backward), and the cycle
   confidence c of the two, the formula of consecutive frames (Eq. 3.1-3.4, times the PnP agreement); the edge
   measures the midpoint of the forward solve and the inverse of the backward one. A loop edge
   whose c is below ``graph.insert_threshold`` is rejected, never inserted as a weak factor, and so is one below
   ``loops.min_confidence`` (a loop edge moves the whole trajectory);
4. **consistency with the odometry**: the correction the edge asks for (its relative pose against the current
   estimate's) must be a drift the path between the two keyframes could have gathered: at most
   ``loops.max_drift`` of that path's length (never less than ``loops.max_drift`` of the scene's median depth) and
   ``loops.max_turn_deg``, both widened by ``loops.gate_sigmas`` of the odometry's own sigmas between them (a
   few weak factors, where tracking failed, allow almost any correction). Two places that look alike (a repeated
   texture, a symmetric room) pass 1-3 with a relative pose that contradicts how far the camera has gone; this
   rejects them.

An accepted edge enters the **global keyframe pose graph** (GTSAM, solved in batch with Levenberg-Marquardt on each
loop event): every keyframe's pose, a tight prior on the first, an odometry edge per consecutive pair (their
relative pose as the fixed-lag smoother left it when the older one left the window, information ~ c_k as in the
smoother, a weak factor below the insertion threshold) and the loop edges, each with a Cauchy kernel
(``loops.kernel`` sigmas) around information ~ c. After the solve a loop edge that the solution leaves more than
``loops.max_chi2`` (whitened squared error) from its measurement is dropped as inconsistent and the graph solved
again. The keyframes then move to the solution, the frames between them follow their keyframes, the global map's
Gaussians follow the frame that inserted them, and the fixed-lag smoother restarts from the window's moved poses
(:meth:`~rrto_slam.backend.factor_graph.PoseSmoother.restart`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np
import torch

from rrto_slam.backend.factor_graph import NoiseConfig, key, pose3
from rrto_slam.config import LoopConfig
from rrto_slam.geometry import relative, rotation_angle
from rrto_slam.images import gray_u8

THUMBNAIL_WIDTH = 32  # the place descriptor's width in pixels (its height keeps the image's aspect)


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """The place descriptor of an (H, W, 3) frame in [0, 1]: grey, area-resized to 32 pixels across, blurred,
    zero-mean and of unit norm (flattened, float32); the dot product of two is their correlation."""
    h, w = rgb.shape[:2]
    size = (THUMBNAIL_WIDTH, max(2, round(THUMBNAIL_WIDTH * h / w)))
    small = cv2.resize(gray_u8(rgb), size, interpolation=cv2.INTER_AREA).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), 1.0)
    small -= small.mean()
    norm = float(np.linalg.norm(small))
    return (small / norm if norm > 0 else small).ravel()


def _relative(world_to_camera_a: np.ndarray, world_to_camera_b: np.ndarray) -> np.ndarray:
    """:func:`rrto_slam.geometry.relative` of NumPy poses: ``Delta_{a->b} = P_b P_a^{-1}``."""
    return relative(torch.as_tensor(world_to_camera_a, dtype=torch.float64),
                    torch.as_tensor(world_to_camera_b, dtype=torch.float64)).numpy()


@dataclass
class LoopCloser:
    """The keyframes' place descriptors, the odometry edges of the global pose graph, the loop edges found and those
    rejected (docs above). Plain arrays and numbers: a checkpoint stores it as it is."""

    cfg: LoopConfig
    places: dict = field(default_factory=dict)  # keyframe -> thumbnail (D,)
    depths: dict = field(default_factory=dict)  # keyframe -> its depth (H, W) float32, for a loop edge's checks
    odometry: dict = field(default_factory=dict)  # keyframe k -> (Delta_{k-1->k} (4, 4), c_k)
    edges: list = field(default_factory=list)  # accepted: {"from", "to", "delta", "c", "inliers"}
    rejected: list = field(default_factory=list)  # {"from", "to", "c", "reason"}
    checked: int = 0  # keyframes looked up

    # -- the keyframes -----------------------------------------------------------------------------------------------
    def add_keyframe(self, k: int, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Keyframe k's place descriptor and depth (the depth lifts its features when a later keyframe checks it)."""
        self.places[k] = thumbnail(rgb)
        if depth is not None:
            self.depths[k] = np.asarray(depth, np.float32)

    def track_odometry(self, poses: dict[int, np.ndarray], confidences: dict[int, float]) -> None:
        """The odometry edges of the keyframes ``poses`` holds (the window's, as the smoother now has them): each one's
        relative pose to the keyframe before and its c_k. An edge whose older keyframe has left the window is no
        longer updated: it keeps the smoother's last word."""
        for k in sorted(poses):
            if k - 1 in poses:
                self.odometry[k] = (_relative(poses[k - 1], poses[k]), float(confidences[k]))

    # -- place recognition --------------------------------------------------------------------------------------------
    def candidates(self, k: int) -> list[tuple[int, float]]:
        """The older keyframes most like keyframe k, best first: [(keyframe, correlation)], at least
        ``min_gap`` keyframes before it and above ``min_similarity``."""
        older = [j for j in self.places if j <= k - self.cfg.min_gap]
        if not older or k not in self.places:
            return []
        scores = np.stack([self.places[j] for j in older]) @ self.places[k]
        order = np.argsort(-scores, kind="stable")[: self.cfg.candidates]
        return [(older[i], float(scores[i])) for i in order if scores[i] >= self.cfg.min_similarity]

    def drift_allows(self, delta: np.ndarray, estimate: np.ndarray, path_m: float, median_depth: float,
                     spread: tuple[float, float] = (0.0, 0.0)) -> str | None:
        """Whether a loop edge's relative pose ``delta`` is a correction of ``estimate`` (the current one) that the
        path between its keyframes (``path_m`` long) could have drifted: None, or why not. ``spread``: the odometry's
        own sigmas between them (rotation in radians, translation; :meth:`odometry_spread`), of which
        ``loops.gate_sigmas`` widen both limits: a stretch of failed tracking (weak factors) allows almost any
        correction."""
        fix = _relative(estimate, delta)
        moved = float(np.linalg.norm(fix[:3, 3]))
        turn = float(np.degrees(rotation_angle(fix[:3, :3])))
        max_turn = self.cfg.max_turn_deg + self.cfg.gate_sigmas * float(np.degrees(spread[0]))
        allowed = self.cfg.max_drift * max(path_m, median_depth) + self.cfg.gate_sigmas * spread[1]
        if turn > max_turn:
            return f"asks a turn of {turn:.1f} deg (at most {max_turn:.1f})"
        if moved > allowed:
            return f"asks a shift of {moved:.3f} (at most {allowed:.3f} over a path of {path_m:.2f})"
        return None

    def odometry_spread(self, j: int, k: int, noise: NoiseConfig, insert_threshold: float) -> tuple[float, float]:
        """The odometry's sigmas from keyframe j to k, its edges' (as the pose graph has them) added in quadrature:
        (rotation, radians; translation)."""
        var = np.zeros(6)
        for i in range(j + 1, k + 1):
            c = self.odometry.get(i, (None, 0.0))[1]
            sigmas = noise.between_sigmas(c) if c >= insert_threshold else noise.weak_sigmas()
            var += sigmas ** 2
        return float(np.sqrt(var[:3].max())), float(np.sqrt(var[3:].max()))

    def reject(self, j: int, k: int, c: float | None, reason: str) -> None:
        self.rejected.append({"from": int(j), "to": int(k), "c": None if c is None else float(c), "reason": reason})

    def accept(self, j: int, k: int, delta: np.ndarray, c: float, inliers: int) -> None:
        self.edges.append({"from": int(j), "to": int(k), "delta": np.asarray(delta, np.float64), "c": float(c),
                           "inliers": int(inliers)})

    # -- the global pose graph ------------------------------------------------------------------------------------
    def solve(self, poses: dict[int, np.ndarray], noise: NoiseConfig, insert_threshold: float) -> dict[int, np.ndarray]:
        """The global pose graph over the keyframes ``poses`` (world-to-camera, their current estimate) solved, the
        loop edges it finds inconsistent dropped (into :attr:`rejected`) and the graph solved again; returns the
        solution, world-to-camera."""
        while True:
            graph, values = self._graph(poses, noise, insert_threshold)
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(100)
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            worst, chi2 = None, self.cfg.max_chi2
            for i, e in enumerate(self.edges):
                plain = gtsam.BetweenFactorPose3(key(e["from"]), key(e["to"]), pose3(np.linalg.inv(e["delta"])),
                                                 self._edge_noise(noise, e["c"]))
                err = 2.0 * plain.error(result)  # the whitened squared error
                if err > chi2:
                    worst, chi2 = i, err
            if worst is None:
                return {k: np.linalg.inv(result.atPose3(key(k)).matrix()) for k in poses}
            e = self.edges.pop(worst)
            self.reject(e["from"], e["to"], e["c"], f"inconsistent with the others after the solve (chi2 {chi2:.1f})")

    def _graph(self, poses: dict[int, np.ndarray], noise: NoiseConfig, insert_threshold: float):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        first = min(poses)
        for k, p in poses.items():
            values.insert(key(k), pose3(np.linalg.inv(p)))
        graph.add(gtsam.PriorFactorPose3(key(first), pose3(np.linalg.inv(poses[first])), noise.prior()))
        for k in sorted(poses):
            if k == first:
                continue
            delta, c = self.odometry.get(k, (_relative(poses[k - 1], poses[k]), 0.0))
            model = noise.between(c) if c >= insert_threshold else noise.weak()
            graph.add(gtsam.BetweenFactorPose3(key(k - 1), key(k), pose3(np.linalg.inv(delta)), model))
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(self.cfg.kernel)
        for e in self.edges:
            robust = gtsam.noiseModel.Robust.Create(kernel, self._edge_noise(noise, e["c"]))
            graph.add(gtsam.BetweenFactorPose3(key(e["from"]), key(e["to"]), pose3(np.linalg.inv(e["delta"])), robust))
        return graph, values

    def _edge_noise(self, noise: NoiseConfig, c: float):
        """A loop edge's noise: ``graph.base_sigmas / sqrt(c)`` times ``loops.sigma_scale``."""
        sigmas = np.asarray(noise.base_sigmas) * self.cfg.sigma_scale / np.sqrt(max(c, 1e-6))
        return gtsam.noiseModel.Diagonal.Sigmas(sigmas)

    # -- what run.json says --------------------------------------------------------------------------------------
    def summary(self) -> dict:
        """run.json's ``loops``: keyframes looked up, edges accepted (each with its c, PnP inliers and measured
        ``Delta_{from->to}``, world-to-camera, rows of 4) and rejected (each with its c and why)."""
        edges = [{**{k: v for k, v in e.items() if k != "delta"}, "delta": np.round(e["delta"], 9).tolist()}
                 for e in self.edges]
        return {"checked": self.checked, "accepted": len(self.edges), "rejected": len(self.rejected),
                "edges": edges, "rejections": list(self.rejected)}


