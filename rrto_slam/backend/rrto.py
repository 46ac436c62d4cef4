"""The paper's back end as one object: steps 3, 4 and 6 of docs/design.md section 1, and the factor graph.

:class:`Backend` takes the frames the front end tracked (their records: world-to-camera poses, the tracked
transitions ``Delta_hat_{k-1->k}``) and

- step 3, :meth:`Backend.confidence`: tracks frame k-1 against frame k's own local model and scores the cycle of
  the two solves, c_k (Eq. 3.1-3.4);
- step 4, :meth:`Backend.warm_start`: the gated kinematic warm start of the next frame (Eq. 4.1);
- factor insertion, :meth:`Backend.insert`: each transition enters the fixed-lag smoother as a between factor whose
  information scales with c_k, or as a deliberately weak one below the insertion threshold (Eq. 6.4);
- step 6, :meth:`Backend.refine`: photometric window refinement over the last |W| poses with the Gaussians frozen
  (Eq. 6.1-6.3), alternating with the factor solve until the solve moves no pose by more than ``graph.settle_px``;
- step 7, :meth:`Backend.close_loops`: loop closure over a global keyframe pose graph (RGB-D input);
- after the last frame, :meth:`Backend.bundle_adjust`: the monocular bundle adjustment over feature tracks.

Poses in and out are world-to-camera (4, 4) float64 tensors, written into the records it is given; it owns no
images but the records', and no Gaussians (the map it is handed is read, and moved only where the map follows a
refined frame). Which steps run is the variant's (:mod:`rrto_slam.variants`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from contextlib import contextmanager

import numpy as np
import torch

from rrto_slam.backend.bundle import bundle_adjust, detect
from rrto_slam.backend.factor_graph import NoiseConfig, PoseSmoother
from rrto_slam.backend.landmarks import LandmarkFront
from rrto_slam.backend.loops import LoopCloser
from rrto_slam.backend.reliability import cycle_confidence, motion_prior, normaliser_floor
from rrto_slam.backend.window import refine_window
from rrto_slam.camera import Intrinsics
from rrto_slam.config import Config
from rrto_slam.devices import identity_pose, to_host
from rrto_slam.geometry import invert, relative, se3_exp, se3_log
from rrto_slam.optim.lm import step_pixels
from rrto_slam.records import FrameRecord
from rrto_slam.tracking import FeatureEstimate, LocalModel, feature_delta, track_pose
from rrto_slam.variants import StagesConfig

Tensor = torch.Tensor
log = logging.getLogger("rrto_slam")
COUNTS = ("warm_started", "fell_back", "between_factors", "weak_factors", "window_refinements")


def settle_pixels(cfg: Config, camera: Intrinsics) -> float:
    """When the window's alternation of photometric refinement and factor solve has settled, in pixels of the image
    tracked: once the factor solve moves no window pose by ``graph.settle_px`` pixels of an image
    ``tracking.tol_px_width`` wide (the rule of the tracker's stop: :func:`~rrto_slam.tracking.pose.pixel_tolerance`),
    or, with ``settle_px`` unset, by ``tracking.tol_px`` pixels of the image itself."""
    settle = cfg.graph.settle_px
    if settle is None:
        return cfg.tracking.tol_px
    return camera.pixels_of_width(settle, cfg.tracking.tol_px_width)


class Backend:
    """``Backend(camera, cfg, variant)``: the smoother (with the ``graph`` variants), c_k, the gate, factor
    insertion and the window alternation. ``counts`` (a dict the caller may share) counts what happened;
    ``timed(stage)`` is the caller's stage timer; ``backward_solver`` has :func:`~rrto_slam.tracking.track_pose`'s
    signature (a seam for tests)."""

    def __init__(self, camera: Intrinsics, cfg: Config, variant: StagesConfig, counts: dict | None = None, timed=None,
                 backward_solver=None):
        self.cam, self.cfg, self.variant = camera, cfg, variant
        self.counts = counts if counts is not None else dict.fromkeys(COUNTS, 0)
        self.timed = timed or _untimed
        self.backward_solver = backward_solver or track_pose
        self.smoother: PoseSmoother | None = None
        # keyframe features found during tracking (:meth:`start_features`): the source at their size, what is kept
        # for the bundle adjustment (not checkpointed: a resumed run's bundle adjustment finds those it lacks), the
        # landmarks' front end (checkpointed with the tracker)
        self.feature_images, self.keep_features = None, False
        self.features: dict[int, tuple] = {}
        self.matches: dict[tuple[int, int], np.ndarray] = {}
        self.front: LandmarkFront | None = None
        self.loops: LoopCloser | None = None  # :meth:`start_loops`
        if variant.graph:
            g = cfg.graph
            noise = NoiseConfig(base_sigmas=list(g.base_sigmas), weak_scale=g.weak_scale, huber=g.huber)
            self.smoother = PoseSmoother(lag=cfg.window.size - 1, noise=noise, insert_threshold=g.insert_threshold)

    # -- step 4: the gated kinematic warm start ---------------------------------------------------------------------
    def warm_start(self, prev: FrameRecord | None) -> tuple[Tensor, str]:
        """The start of frame k's forward solve: ``Delta_hat_{k-2->k-1}`` where the variant uses a motion prior and,
        gated, ``c_{k-1} >= tau_c`` (Eq. 4.1); else identity. Returns the start and what decided it."""
        if not self.variant.motion_prior or prev is None or prev.delta is None:
            return identity_pose(), "identity"
        init, used = motion_prior(prev.delta.numpy(), prev.confidence, self.cfg.reliability.tau_c,
                                  gated=self.variant.gate)
        self.counts["warm_started" if used else "fell_back"] += 1
        return torch.from_numpy(init), "prior" if used else "fallback"

    # -- step 3: backward tracking and the cycle confidence -------------------------------------------------------
    def confidence(self, local: LocalModel, delta: Tensor, init: Tensor, prev: FrameRecord, rec: FrameRecord,
                   features: FeatureEstimate | None = None) -> float:
        """c_k of ``delta`` = ``Delta_hat_{k-1->k}``: frame k-1 (``prev``) tracked against frame k's own local model
        (``local``), independently of the forward solve: from identity (``reliability.backward_init``; or the
        inverse of the forward solve's start), never from the forward result; with a feature estimate, its inverse
        is the backward solve's candidate start too. The cycle's terms go into ``rec``.

        c_k is the paper's cycle term ``c`` (Eq. 3.4); with a feature estimate, times how well the forward
        transition explains its PnP inliers against PnP's own pose (:meth:`FeatureEstimate.agreement`): both
        solves can settle in one wrong minimum near a shared start, which closes the cycle but leaves the features
        unexplained."""
        rel = self.cfg.reliability
        start = invert(init) if rel.backward_init == "inverse_init" else identity_pose()
        candidates = [invert(torch.from_numpy(features.delta))] if features is not None else []
        with self.timed("backward_tracking"):
            back = self.backward_solver(local.cloud, self.cam, prev.rgb, prev.depth, start, self._backward_settings,
                                        self.cfg.backend, local.median_depth, local.measured, candidates=candidates,
                                        compiled=self.cfg.compiled_kernels)
        cc, c = self._cycle(delta, back.delta, local.median_depth)
        rec.update(c=c, e_t=cc.e_t, e_t_norm=cc.e_t_norm, e_r_deg=np.degrees(cc.e_r), backward_iters=back.iters)
        if features is not None:
            rec.feature_agreement = features.agreement(delta.numpy(), self.cam, rel.feature_sigma_px)
            c *= rec.feature_agreement
        rec.update(confidence=c)
        return c

    def _cycle(self, forward: Tensor, backward: Tensor, median_depth: float):
        """The cycle of a forward and a backward solve (Eq. 3.1-3.4): its terms and c (0 where it is not finite)."""
        rel = self.cfg.reliability
        # the paper's variants keep its eps; those with the feature start floor it at a pixel's worth of translation
        eps_px = rel.eps_px if self.variant.features else 0.0
        eps = normaliser_floor(rel.eps, eps_px, median_depth, self.cam.focal)
        cc = cycle_confidence(forward.numpy(), backward.numpy(), rel.theta0_deg, eps)
        return cc, (cc.c if np.isfinite(cc.c) else 0.0)  # a backward solve that broke down vouches for nothing

    @property
    def _backward_settings(self):
        """The tracking settings of the backward solve: the tracker's, with its stop at ``reliability.backward_tol_px``
        where that is set."""
        tol = self.cfg.reliability.backward_tol_px
        return self.cfg.tracking if tol is None else dataclasses.replace(self.cfg.tracking, tol_px=tol)

    # -- factor insertion ------------------------------------------------------------------------------------------
    def insert(self, k: int, rec: FrameRecord) -> None:
        """Keyframe k into the smoother: the anchor prior for k = 0, else the between factor of its transition with
        information ~ c_k where c_k reaches ``graph.insert_threshold``, a deliberately weak one below (Eq. 6.4)."""
        if self.smoother is None:
            return
        with self.timed("graph"):
            if k == 0:
                self.smoother.add_first(0, rec.pose.numpy())
                return
            confident = self.smoother.add_transition(k - 1, k, rec.delta.numpy(), rec.confidence, rec.pose.numpy())
            rec.factor = "between" if confident else "weak"
            self.counts["between_factors" if confident else "weak_factors"] += 1

    # -- keyframe features and landmarks ------------------------------------------------------------------------------
    def start_features(self, source, depth: str) -> bool:
        """Keyframe features found during tracking, on monocular input (SIFT at ``bundle.width`` pixels across, or
        native where that is narrower; found beside each keyframe's tracking): for the feature landmarks in the
        smoother (:mod:`rrto_slam.backend.landmarks`: with the factor graph and ``landmarks.enabled``), and kept for
        the bundle adjustment after the last frame (``bundle.enabled``), which then matches only the pairs the
        landmarks have not. Returns whether they are found."""
        landmarks = self.smoother is not None and depth != "sensor" and self.cfg.landmarks.enabled
        self.keep_features = self.adjusts(depth)
        if not (landmarks or self.keep_features):
            return False
        self.feature_images = _at_width(source, self.cfg.bundle.width)
        if landmarks and self.front is None:  # a resumed run's comes from its checkpoint
            self.front = LandmarkFront(self.feature_images.intrinsics, self.cfg.landmarks, self.cfg.bundle)
        return True

    def keyframe_features(self, position: int | None, beside):
        """The features of the source's frame ``position`` (:meth:`start_features`), found on ``beside`` (a
        :class:`~rrto_slam.threads.SecondThread`): a future of :func:`~rrto_slam.backend.bundle.detect`'s result,
        or None where none are found."""
        if self.feature_images is None or position is None:
            return None

        def find():
            with self.timed("features"):
                return detect([self.feature_images[position].rgb], self.cfg.bundle)[0]

        return beside.run(find)

    def add_features(self, k: int, records: list[FrameRecord], features) -> None:
        """Keyframe k's ``features`` (:meth:`keyframe_features`): kept for the bundle adjustment, and into the
        landmarks' front end, where they run: the landmarks it sees again get its observations, and the tracks that
        now qualify enter the smoother at the records' poses."""
        if self.keep_features:
            self.features[k] = features
        if self.front is None:
            return
        lm, front = self.cfg.landmarks, self.front
        lag = self.cfg.window.size - 1
        with self.timed("landmarks"):
            touched, matches = front.add(k, features, keep=lag)
            if self.keep_features:
                self.matches.update(matches)
            seen = 0
            pose = records[k].pose.numpy()
            for t in touched:
                if t in front.landmarks and self.smoother.holds_landmark(t) and front.explains(t, k, pose):
                    self.smoother.add_observation(t, k, front.observation(t, k), front.lens, lm.sigma_px, lm.huber_px)
                    seen += 1
            held_from = max(0, k - lag)
            poses = {f: records[f].pose.numpy() for f in range(held_from, k + 1)}
            new = front.candidates(touched, held_from, poses)
            for t, x, obs in new:
                self.smoother.add_landmark(t, x, obs, front.lens, lm.sigma_px, lm.huber_px)
                front.landmarks[t] = x
        records[k].update(landmarks_seen=seen, landmarks_new=len(new))

    # -- step 7: loop closure ----------------------------------------------------------------------------------------
    def start_loops(self, depth: str) -> bool:
        """Loop closure runs with the factor graph, ``loops.enabled`` and a depth sensor (:mod:`~.loops`); a
        resumed run's loop closer comes from its checkpoint. Returns whether it runs."""
        if self.smoother is not None and depth == "sensor" and self.cfg.loops.enabled and self.loops is None:
            self.loops = LoopCloser(self.cfg.loops)
        return self.loops is not None

    def close_loops(self, records: list[FrameRecord], gmap, local: LocalModel, fit_local) -> None:
        """Step 7 for the newest keyframe of ``records`` (its local model ``local``; ``fit_local(rgb, depth)`` fits
        another keyframe's): its odometry edges and place descriptor kept, the older keyframes most like it checked
        (:mod:`~.loops`) and, where one is accepted, the global pose graph solved and everything moved to it: the
        keyframes, the map's Gaussians with the frame that inserted them, and the smoother (restarted from the
        window's moved poses)."""
        if self.loops is None:
            return
        k, lag = len(records) - 1, self.cfg.window.size - 1
        rec = records[k]
        with self.timed("loops"):
            held = range(max(0, k - lag), k + 1)
            self.loops.track_odometry({i: records[i].pose.numpy() for i in held},
                                      {i: records[i].confidence or 0.0 for i in held})
            self.loops.add_keyframe(k, to_host(rec.rgb), None if rec.depth is None else to_host(rec.depth))
            candidates = self.loops.candidates(k) if rec.depth is not None and local is not None else []
            if not candidates:
                return
            self.loops.checked += 1
            j = self._loop_edge(k, candidates, records, local, fit_local)
            rec.update(loop_candidates=len(candidates), loop_to=j)
            if j is None:
                return
            solved = self.loops.solve({i: r.pose.numpy() for i, r in enumerate(records)}, self.smoother.noise,
                                      self.cfg.graph.insert_threshold)
            for i, r in enumerate(records):
                new = torch.from_numpy(solved[i])
                if gmap is not None:
                    gmap.move_frame(i, r.map_pose, new.float())
                r.pose, r.map_pose = new, new.float()
            self.smoother.restart({i: solved[i] for i in held}, {i: records[i].confidence or 0.0 for i in held})

    def _loop_edge(self, k: int, candidates: list[tuple[int, float]], records: list[FrameRecord], local: LocalModel,
                   fit_local) -> int | None:
        """The checks of :mod:`~.loops` on keyframe k's ``candidates``: the one with most PnP inliers goes through the
        photometric check and the drift check; returns the older keyframe of the edge accepted, or None."""
        lc, rel, rec = self.cfg.loops, self.cfg.reliability, records[k]
        rgb_k = to_host(rec.rgb)
        best = None
        for j, _ in candidates:
            est = feature_delta(to_host(records[j].rgb), self.loops.depths[j], rgb_k, self.cam, self.cfg.features)
            if est is not None and est.inliers >= lc.min_inliers and (best is None or est.inliers > best[1].inliers):
                best = (j, est)
        if best is None:
            return None
        j, est = best
        depth_j = torch.from_numpy(self.loops.depths[j]).to(rec.depth.device)
        model_j = fit_local(records[j].rgb, self.loops.depths[j])
        start = torch.from_numpy(est.delta)
        backend, compiled = self.cfg.backend, self.cfg.compiled_kernels
        fwd = track_pose(model_j.cloud, self.cam, rec.rgb, rec.depth, start, self.cfg.tracking, backend,
                         model_j.median_depth, model_j.measured, compiled=compiled)
        bwd = self.backward_solver(local.cloud, self.cam, records[j].rgb, depth_j, invert(start),
                                   self._backward_settings, backend, local.median_depth, local.measured,
                                   compiled=compiled)
        c = self._cycle(fwd.delta, bwd.delta, local.median_depth)[1] * est.agreement(fwd.delta.numpy(), self.cam,
                                                                                    rel.feature_sigma_px)
        for floor, name in ((self.cfg.graph.insert_threshold, "the insertion threshold"),
                            (lc.min_confidence, "loops.min_confidence")):
            if c < floor:
                self.loops.reject(j, k, c, f"c {c:.2f} below {name}")
                return None
        measured = fwd.delta @ se3_exp(0.5 * se3_log(invert(fwd.delta) @ invert(bwd.delta)))  # the solves' midpoint
        centres = np.stack([invert(r.pose)[:3, 3].numpy() for r in records[j:k + 1]])
        path = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
        spread = self.loops.odometry_spread(j, k, self.smoother.noise, self.cfg.graph.insert_threshold)
        why = self.loops.drift_allows(measured.numpy(), relative(records[j].pose, rec.pose).numpy(), path,
                                      local.median_depth, spread)
        if why is not None:
            self.loops.reject(j, k, c, why)
            return None
        self.loops.accept(j, k, measured.numpy(), c, est.inliers)
        return j

    # -- step 6: retrospective correction ----------------------------------------------------------------------------
    def window_weights(self, window: list[FrameRecord]) -> list[float] | None:
        """Each transition's weight c_i in L_cons (Eq. 6.2): c_k, 1 (uniform; 0 where tracking failed), or None
        (no L_cons)."""
        if self.variant.consistency == "uniform":
            return [0.0 if r.failed else 1.0 for r in window[1:]]
        if self.variant.consistency == "confidence":
            return [float(r.confidence) for r in window[1:]]
        return None

    @property
    def _window_settings(self):
        """The tracking settings the window refinement runs with: the tracker's, its full-resolution depth weight
        ``window.lambda_depth_fine`` where that is set."""
        fine = self.cfg.window.lambda_depth_fine
        return self.cfg.tracking if fine is None else dataclasses.replace(self.cfg.tracking, lambda_depth_fine=fine)

    def refine(self, records: list[FrameRecord], gmap, median_depth: float, pool=None) -> None:
        """Step 6 over the last |W| keyframes of ``records``: the photometric window refinement (Eq. 6.1-6.3,
        anchor and Gaussians frozen) alternating with the factor solve for up to ``graph.rounds`` rounds; each
        round's solved poses are the next one's start. The refined poses are written into the records (and, with
        ``mapping.follow_refined``, the map's Gaussians follow their frames); the outcome goes into the newest
        record. ``pool``: an executor the refinement may run its second half-window on."""
        k = len(records) - 1
        s = max(0, k - self.cfg.window.size + 1)
        window = records[s:]
        weights = self.window_weights(window)
        rounds = (1 if self.smoother is None else self.cfg.landmarks.rounds if self.front is not None
                  else self.cfg.graph.rounds)
        iters = done = 0
        cloud = gmap.geometry_before(s) if self.cfg.window.older_geometry else gmap.cloud
        focal, settle_px = max(self.cam.fx, self.cam.fy), settle_pixels(self.cfg, self.cam)
        unit_px = self.cam.pixels_of_width(1.0, self.cfg.tracking.tol_px_width)  # frames.csv's pixel
        solved_px = []  # per round: the factor solve's largest image motion of a window pose, pixels
        while done < rounds:
            with self.timed("window"):
                res = refine_window(cloud, self.cam, [r.rgb for r in window], [r.depth for r in window],
                                    [r.pose for r in window], [r.delta for r in window[1:]], weights,
                                    self.cfg.window, self._window_settings, self.cfg.backend, median_depth,
                                    self.cfg.reliability.eps, pool, self.cfg.compiled_kernels)
            iters += res.iters
            done += 1
            for r, p in zip(window[1:], res.poses[1:]):
                r.pose = p
            if self.smoother is not None:
                solve_px = self._factor_solve(records, s, res.poses, focal, median_depth)
                solved_px.append(solve_px)
                if solve_px < settle_px:  # settled: another round would land where this one did
                    break
        if self.cfg.mapping.follow_refined:
            for i, r in enumerate(window[1:], start=s + 1):
                moved = r.pose.float()
                gmap.move_frame(i, r.map_pose, moved)
                r.map_pose = moved
        self.counts["window_refinements"] += 1
        records[-1].update(window_rounds=done, window_iters=iters, window_loss=res.loss_after)
        if solved_px:
            records[-1].update(graph_px=solved_px[0] / unit_px,
                               graph_px_last=solved_px[-1] / unit_px if len(solved_px) > 1 else None)

    def _factor_solve(self, records: list[FrameRecord], s: int, refined: list[Tensor], focal: float,
                      median_depth: float) -> float:
        """The window's refined poses into the smoother as relative factors (``graph.refine_sigmas``), one solve,
        the solved poses written back. Returns the largest image motion the solve gave a window pose, pixels."""
        k = len(records) - 1
        moved = 0.0
        with self.timed("graph"):
            self.smoother.set_window(s, {s + j: p.numpy() for j, p in enumerate(refined)}, self.cfg.graph.refine_sigmas)
            for i, p in self.smoother.solve().items():
                if s <= i <= k:
                    solved = torch.from_numpy(p)
                    step = se3_log(solved @ invert(records[i].pose))
                    moved = max(moved, step_pixels(step, focal, median_depth))
                    records[i].pose = solved
        return moved

    # -- after the last frame --------------------------------------------------------------------------------------
    def adjusts(self, depth: str) -> bool:
        """Whether :meth:`bundle_adjust` applies: monocular input (``depth`` other than sensor) and
        ``bundle.enabled`` (which the variant presets set)."""
        return depth != "sensor" and self.cfg.bundle.enabled

    def bundle_adjust(self, records: list[FrameRecord], gmap, source, depth: str) -> dict | None:
        """After the last frame, on monocular input with ``bundle.enabled``: every keyframe pose of ``records``
        refined by a global bundle adjustment over feature tracks found at ``bundle.width`` pixels across (or
        native, where that is narrower); the map's Gaussians follow their frames (pose and depth scale). Returns
        what run.json records, ``None`` where the stage does not apply."""
        if not self.adjusts(depth):
            return None
        with self.timed("bundle"):
            src = _at_width(source, self.cfg.bundle.width)
            images = (src[r.position].rgb for k, r in enumerate(records) if k not in self.features)
            try:
                res = bundle_adjust(images, [r.pose.numpy() for r in records], src.intrinsics,
                                    [r.confidence for r in records[1:]], self.cfg.bundle,
                                    camera_guessed=source.intrinsics_guessed, features=self.features,
                                    matches=self.matches)
            except (RuntimeError, ValueError, OSError) as exc:  # a solve GTSAM cannot factor: the run's tracking
                # stands, and keeps its outputs
                log.warning("bundle adjustment failed (%s: %s); the tracked poses stand", type(exc).__name__, exc)
                return {"applied": False, "error": f"{type(exc).__name__}: {exc}"}
            if res is None:
                return {"applied": False}
            for k, (r, new, scale) in enumerate(zip(records, res.poses, res.depth_scales)):
                new = torch.from_numpy(new)
                if gmap is not None:
                    gmap.move_frame(k, r.map_pose, new.float(), float(scale))
                r.pose, r.map_pose = new, new.float()
            # the frames between keep their transitions as tracked: scaling each by its keyframe's depth scale (the
            # median ratio over that frame's tracks) was tried and raised ATE on the 7-Scenes video
        return {"applied": True, **res.summary(), "size": list(src.resolution)}

    def factor_counts(self) -> dict:
        """The smoother's own count of between and weak factors (empty without one)."""
        if self.smoother is None:
            return {}
        return {"weak_factors": self.smoother.weak_factors, "between_factors": self.smoother.between_factors}


def _at_width(source, width: int | None):
    """``source`` at ``width`` pixels across, or native where that is narrower (or ``width`` is None)."""
    return source.at_width(width if width is not None and width < source.native_intrinsics.width else None)


@contextmanager
def _untimed(stage: str):
    t = time.perf_counter()
    yield t
