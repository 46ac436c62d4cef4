"""GTSAM fixed-lag smoother over the trajectory (docs/design.md section 1, step 6: the factor solve).

Keys are ``gtsam.symbol('x', k)`` with timestamp k (the frame's position in the tracked sequence). GTSAM holds
camera-to-world poses ``T_k = P_k^{-1}``; a tracked ``Delta_{a->b} = P_b P_a^{-1}`` (world-to-camera convention)
is the between-measurement ``T_a^{-1} T_b = Delta_{a->b}^{-1}``. Noise models are built in one place
(:class:`NoiseConfig`); tangent order is GTSAM's [rotation, translation].

BatchFixedLagSmoother is used: it re-linearises the whole lag window every update, which with a 5-pose lag costs
microseconds, and it has no iSAM2 ordering state that could go indeterminate when a pose is only weakly tied.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from rrto_slam.config import GraphConfig


def key(k: int) -> int:
    return gtsam.symbol("x", k)


def landmark_key(j: int) -> int:
    return gtsam.symbol("l", j)


def _is_pose(k: int) -> bool:
    return gtsam.Symbol(k).chr() == ord("x")


@dataclass
class NoiseConfig:
    """Standard deviations, [rotation (rad) x3, translation (scene units) x3]."""

    # defaults: the configuration's (stated once, in GraphConfig)
    base_sigmas: list[float] = field(default_factory=lambda: list(GraphConfig().base_sigmas))
    prior_sigmas: list[float] = field(default_factory=lambda: [1e-6] * 6)
    weak_scale: float = GraphConfig.weak_scale  # a deliberately weak factor: base sigmas times this
    huber: float | None = GraphConfig.huber  # Huber threshold (in sigmas) on between factors; None = Gaussian

    def between(self, confidence: float) -> gtsam.noiseModel.Base:
        """Information proportional to the confidence: sigmas = base_sigmas / sqrt(c)."""
        return self._wrap(gtsam.noiseModel.Diagonal.Sigmas(self.between_sigmas(confidence)))

    def between_sigmas(self, confidence: float) -> np.ndarray:
        return np.asarray(self.base_sigmas) / np.sqrt(confidence)

    def weak_sigmas(self) -> np.ndarray:
        return np.asarray(self.base_sigmas) * self.weak_scale

    def sigmas(self, sigmas) -> gtsam.noiseModel.Base:
        return self._wrap(gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64)))

    def weak(self) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Diagonal.Sigmas(self.weak_sigmas())

    def prior(self) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(self.prior_sigmas))

    def _wrap(self, model):
        if self.huber is None:
            return model
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.huber), model)


class PoseSmoother:
    """Fixed-lag smoother fed with tracked transitions and extra relative-pose factors.

    GTSAM's smoother cannot be serialised from Python, so a stored PoseSmoother keeps the calls that built it
    (their arguments are plain arrays) and restoring it replays them into a fresh smoother: the solver is
    deterministic, so the replayed state is the same one (this is what a checkpoint stores). Only the building
    calls (:attr:`REPLAYED`) are replayed; a stored state naming any other is refused.
    """

    REPLAYED = ("add_first", "add_transition", "add_relative", "set_window", "add_landmark", "add_observation",
                "solve", "restart")

    def __init__(self, lag: float, noise: NoiseConfig | None = None, insert_threshold: float = 0.5):
        self._init_args = (lag, noise, insert_threshold)
        self._calls: list[tuple[str, tuple]] = []
        self.noise = noise or NoiseConfig()
        self.insert_threshold = insert_threshold
        self.smoother = gtsam.BatchFixedLagSmoother(float(lag))
        self.weak_factors = 0
        self.between_factors = 0
        self.landmarks = 0
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps: dict[int, float] = {}
        self._known: set[int] = set()
        self._window_factors: dict[int, object] = {}  # pose -> its latest refinement prior, in the smoother
        self._staged_window: dict[int, object] = {}

    def __getstate__(self) -> dict:
        return {"init_args": self._init_args, "calls": list(self._calls)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(*state["init_args"])
        for name, args in state["calls"]:
            if name not in self.REPLAYED:
                raise ValueError(f"PoseSmoother: {name!r} is not a call that builds a smoother")
            getattr(self, name)(*args)

    def _log(self, name: str, *args) -> None:
        self._calls.append((name, tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in args)))

    # -- building ----------------------------------------------------------------------------------------------
    def add_first(self, k: int, world_to_camera: np.ndarray) -> None:
        """The anchor: a tight prior on the first pose."""
        self._log("add_first", k, world_to_camera)
        self._add_pose(k, world_to_camera)
        self._graph.add(gtsam.PriorFactorPose3(key(k), pose3(np.linalg.inv(world_to_camera)), self.noise.prior()))

    def add_transition(self, k_prev: int, k: int, delta: np.ndarray, confidence: float,
                       initial_world_to_camera: np.ndarray) -> bool:
        """Pose k with the tracked ``Delta_{k_prev->k}``: a between factor with information ~ c when confident,
        otherwise a deliberately weak one so that pose k is never unconstrained. Returns whether it was confident.
        """
        self._log("add_transition", k_prev, k, delta, confidence, initial_world_to_camera)
        self._add_pose(k, initial_world_to_camera)
        measured = pose3(np.linalg.inv(delta))
        confident = confidence >= self.insert_threshold
        noise = self.noise.between(confidence) if confident else self.noise.weak()
        self._graph.add(gtsam.BetweenFactorPose3(key(k_prev), key(k), measured, noise))
        if confident:
            self.between_factors += 1
        else:
            self.weak_factors += 1
        return confident

    def add_relative(self, a: int, b: int, delta: np.ndarray, sigmas) -> None:
        """Any other relative measurement ``Delta_{a->b}`` (e.g. the photometric window refinement's result)."""
        self._log("add_relative", a, b, delta, sigmas)
        measured = pose3(np.linalg.inv(delta))
        self._graph.add(gtsam.BetweenFactorPose3(key(a), key(b), measured, self.noise.sigmas(sigmas)))

    def set_window(self, anchor: int, world_to_camera: dict[int, np.ndarray], sigmas) -> None:
        """The photometric window refinement's result: each refined pose (all but the fixed ``anchor``) aligned to
        the frozen global model, which lives in the world frame, enters as a prior on that pose with fixed
        ``sigmas``. At the next :meth:`solve` it replaces the previous refinement's prior on the same pose, so a
        pose re-measured every round and every frame holds one such factor; a pose that leaves the window keeps its
        last one until it is marginalised, so the map alignment is carried into the smoother's past.
        """
        self._log("set_window", anchor, {i: np.array(p, copy=True) for i, p in world_to_camera.items()},
                  list(sigmas))
        noise = self.noise.sigmas(sigmas)
        self._staged_window = {
            i: gtsam.PriorFactorPose3(key(i), pose3(np.linalg.inv(p_i)), noise)
            for i, p_i in sorted(world_to_camera.items()) if i != anchor
        }

    def add_landmark(self, j: int, point: np.ndarray, observations: list[tuple[int, np.ndarray]], lens,
                     sigma_px: float, huber_px: float) -> None:
        """Feature landmark j at world ``point`` with its observations [(pose k, pixel (2,)), ...]: a projection
        factor each (Huber, ``sigma_px``; ``lens`` = [fx, fy, cx, cy] of the image the pixels are in). The landmark's
        timestamp is its first observation's: it is marginalised together with the first pose that saw it, so a
        marginal ties the poses left and never the landmarks (a dense block over hundreds of landmarks would cost
        the solve seconds)."""
        self._log("add_landmark", j, np.asarray(point, np.float64), [(int(k), np.asarray(uv, np.float64))
                                                                      for k, uv in observations],
                  list(lens), sigma_px, huber_px)
        self._values.insert(landmark_key(j), np.asarray(point, np.float64))
        # a loose prior keeps the point determinate where a solve step puts it behind the cameras (GTSAM's projection
        # factors then give no gradient): a hundred times the distance to its first camera
        far = 100.0 * float(np.linalg.norm(np.asarray(point) - self._centre(observations[0][0])))
        self._graph.add(gtsam.PriorFactorPoint3(landmark_key(j), np.asarray(point, np.float64),
                                                gtsam.noiseModel.Isotropic.Sigma(3, max(far, 1e-6))))
        for k, uv in observations:
            self._graph.add(_projection(k, j, uv, lens, sigma_px, huber_px))
        self._stamps[landmark_key(j)] = float(min(k for k, _ in observations))
        self.landmarks += 1

    def add_observation(self, j: int, k: int, uv: np.ndarray, lens, sigma_px: float, huber_px: float) -> None:
        """Landmark j (still in the smoother: :meth:`holds_landmark`) seen again, by pose k."""
        self._log("add_observation", j, k, np.asarray(uv, np.float64), list(lens), sigma_px, huber_px)
        self._graph.add(_projection(k, j, uv, lens, sigma_px, huber_px))

    def _centre(self, k: int) -> np.ndarray:
        """Pose k's camera centre: pending, else the smoother's estimate."""
        if self._values.exists(key(k)):
            return np.asarray(self._values.atPose3(key(k)).translation())
        return np.asarray(self.smoother.calculateEstimatePose3(key(k)).translation())

    def holds_landmark(self, j: int) -> bool:
        """Whether landmark j is in the smoother, or waits for its next solve (not marginalised)."""
        return landmark_key(j) in self._stamps or landmark_key(j) in self.smoother.timestamps()

    def _add_pose(self, k: int, world_to_camera: np.ndarray) -> None:
        if k in self._known:
            raise ValueError(f"pose {k} was already added")
        self._known.add(k)
        self._values.insert(key(k), pose3(np.linalg.inv(world_to_camera)))
        self._stamps[key(k)] = float(k)

    def restart(self, world_to_camera: dict[int, np.ndarray], confidences: dict[int, float],
                counts: tuple[int, int, int] | None = None) -> None:
        """Start afresh from the consecutive poses ``world_to_camera`` (a loop closure moved them): a tight prior on
        the first, each next one tied to the one before by its current relative pose with its transition's c_k
        (``confidences``), then one solve. What the smoother held before is let go, the factor counts stay, and the
        stored calls become this one alone (a checkpoint replays it)."""
        counts = counts or (self.between_factors, self.weak_factors, self.landmarks)
        poses = {int(k): np.array(p, np.float64) for k, p in world_to_camera.items()}
        confidences = {int(k): float(c) for k, c in confidences.items()}
        self.__init__(*self._init_args)
        ks = sorted(poses)
        self.add_first(ks[0], poses[ks[0]])
        for a, b in zip(ks, ks[1:]):
            self.add_transition(a, b, poses[b] @ np.linalg.inv(poses[a]), confidences[b], poses[b])
        self.solve()
        self.between_factors, self.weak_factors, self.landmarks = counts
        self._calls = [("restart", (poses, confidences, tuple(counts)))]

    # -- solving ---------------------------------------------------------------------------------------------
    def solve(self) -> dict[int, np.ndarray]:
        """Push the pending factors and poses, optimise, return world-to-camera poses of the poses in the lag."""
        self._log("solve")
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for kk, t in self._stamps.items():
            stamps[kk] = t
        remove: list[int] = []
        if self._staged_window:
            replaced = [self._window_factors[i] for i in self._staged_window if i in self._window_factors]
            remove = self._factor_indices(replaced)  # those not marginalised away meanwhile
            for f in self._staged_window.values():
                self._graph.add(f)
            self._window_factors.update(self._staged_window)
            self._staged_window = {}
        self.smoother.update(self._graph, self._values, stamps, remove)
        held = {gtsam.Symbol(kk).index() for kk in self.smoother.timestamps() if _is_pose(kk)}
        self._window_factors = {i: f for i, f in self._window_factors.items() if i in held}  # drop marginalised
        self._graph, self._values, self._stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        est = self.smoother.calculateEstimate()
        return {gtsam.Symbol(kk).index(): np.linalg.inv(est.atPose3(kk).matrix()) for kk in est.keys()
                if _is_pose(kk)}

    def landmark_positions(self) -> dict[int, np.ndarray]:
        """World positions of the landmarks the smoother holds, by landmark index."""
        est = self.smoother.calculateEstimate()
        return {gtsam.Symbol(kk).index(): np.asarray(est.atPoint3(kk)) for kk in est.keys() if not _is_pose(kk)}

    def _factor_indices(self, factors: list) -> list[int]:
        graph = self.smoother.getFactors()
        found = []
        for i in range(graph.size()):
            f = graph.at(i)
            if f is not None and any(f.equals(g, 1e-12) for g in factors):
                found.append(i)
        return found

    @property
    def size(self) -> int:
        """Factors held by the smoother (marginals included)."""
        graph = self.smoother.getFactors()
        return sum(graph.at(i) is not None for i in range(graph.size()))


def _projection(k: int, j: int, uv, lens, sigma_px: float, huber_px: float):
    """Pose k (camera-to-world) sees landmark j at pixel ``uv``: a pinhole projection factor, Huber in pixels."""
    fx, fy, cx, cy = (float(v) for v in lens)
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_px / sigma_px),
                                           gtsam.noiseModel.Isotropic.Sigma(2, sigma_px))
    return gtsam.GenericProjectionFactorCal3_S2(np.asarray(uv, np.float64), noise, key(k), landmark_key(j),
                                                gtsam.Cal3_S2(fx, fy, 0.0, cx, cy))


def pose3(matrix: np.ndarray) -> gtsam.Pose3:
    """A 4x4 rigid transform as a GTSAM Pose3."""
    m = np.asarray(matrix, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(m[:3, :3]), m[:3, 3])
