"""The per-frame sequencer: one frame through the front end, the back end and the mapping (docs/design.md
section 1).

For each frame k > 0: the back end's warm start (step 4), forward tracking of ``Delta_hat_{k-1->k}`` against the
frozen local model of frame k-1 (step 2), frame k's local model (step 1) and the back end's backward solve for c_k
(step 3), the commit ``P_k = Delta_hat P_{k-1}`` (world-to-camera) with the global model's growth (step 5), factor
insertion, and the back end's window refinement alternating with the factor solve (step 6). Which of these run is
the variant's (:mod:`rrto_slam.variants`). The stages are functions and objects of their own modules; this file
only sequences them.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager

import numpy as np
import torch

from rrto_slam.backend.rrto import Backend
from rrto_slam.camera import Intrinsics
from rrto_slam.config import Config
from rrto_slam.depth import fill_invalid, valid_mask
from rrto_slam.depth.monocular import keyframes_ahead, make_depth_source
from rrto_slam.devices import identity_pose, to_host
from rrto_slam.errors import InputError
from rrto_slam.geometry import invert, se3_log
from rrto_slam.mapping.feed import MapFeed
from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.optim.lm import step_pixels
from rrto_slam.records import FrameRecord, RunResult
from rrto_slam.threads import SecondThread
from rrto_slam.tracking import FeatureEstimate, LocalModel, build_local_model, feature_delta, track_pose
from rrto_slam.tracking.forward import track_checked

Tensor = torch.Tensor
log = logging.getLogger("rrto_slam")
NEWER = {"between": [], "landmark_front": None, "loops": None}  # state keys some checkpoints predate: their default
KEYFRAME_PX_WIDTH = 160  # ``keyframe_px`` counts pixels of an image this wide (Intrinsics.pixels_of_width)


def _no_depth(frame) -> str:
    """Why a frame of a source with depth has none: an empty depth frame, or no depth frame at all."""
    if frame.depth_name is None:
        return f"{frame.name}: no depth frame is associated with the frame (none listed near its timestamp)"
    return f"{frame.depth_name}: the depth frame has no valid pixel"


def _backend_part(name: str, doc: str) -> property:
    """A tracker attribute that is the back end's ``name`` (the checkpoint stores it with the tracker's state)."""
    return property(lambda self: getattr(self.backend, name), lambda self, v: setattr(self.backend, name, v), doc=doc)


class Tracker:
    """The per-frame sequencer of docs/design.md section 1: :meth:`step` runs one frame through the front end
    (local model, forward tracking: steps 1-2), the back end (:class:`~rrto_slam.backend.rrto.Backend`: steps 3, 4
    and 6, the factor graph) and the mapping (step 5).

    State: one :class:`~rrto_slam.records.FrameRecord` per tracked frame (poses, transitions, confidences, images,
    what happened to the frame), the local model of the latest frame, the global model and the back end's smoother.
    The tracker and its back end are the only writers of poses; the map reads them from the records.
    """

    STATE_KEYS = ("records", "between", "gmap", "local", "smoother", "landmark_front", "loops", "depth_source",
                  "timings", "counts")
    COUNTS = ("warm_started", "fell_back", "between_factors", "weak_factors", "window_refinements", "retries",
              "failures", "turned_starts", "feature_starts", "between_frames", "promoted_keyframes")

    def __init__(self, camera: Intrinsics, cfg: Config, n_frames: int | None = None, depth: str = "sensor",
                 forward_solver=None, backward_solver=None):
        self.cam, self.cfg, self.variant = camera, cfg, cfg.stages
        self.depth = depth  # "sensor", "geometric" (the model and triangulation) or "network:NAME"
        self.n_frames = n_frames
        self.device = torch.device(cfg.device)  # :mod:`rrto_slam.devices`
        # the relative pose solver (:func:`rrto_slam.tracking.track_pose`'s signature) of step 2; step 3's is the
        # back end's
        self.forward_solver = forward_solver or track_pose
        self.depth_source = make_depth_source(depth, camera, cfg)  # monocular input's depth; None with a sensor
        self.gmap = (GlobalMap(camera, cfg.mapping, cfg.backend, cfg.seed, cfg.compiled_kernels)
                     if cfg.mapping.enabled else None)
        self.records: list[FrameRecord] = []  # the keyframes (every tracked frame with ``keyframe_every`` 1)
        self.between: list[FrameRecord] = []  # the frames between keyframes (``FrameRecord.anchor``)
        self.local = None
        self.timings = {"depth": 0.0, "local_model": 0.0, "tracking": 0.0, "backward_tracking": 0.0, "mapping": 0.0,
                        "window": 0.0, "graph": 0.0, "features": 0.0, "landmarks": 0.0, "loops": 0.0, "bundle": 0.0}
        self.counts = dict.fromkeys(self.COUNTS, 0)
        self.backend = Backend(camera, cfg, self.variant, self.counts, self._timed, backward_solver)
        self.backend.start_loops(depth)
        self._threads()

    def _threads(self) -> None:
        self.beside = SecondThread(self.cfg.overlap_stages)  # where independent stages overlap
        # the map takes frame k in beside frame k+1 where nothing before the next frame's own map update reads the
        # map: without the window refinement (it aligns to the map the frame has just updated) and with a depth
        # sensor (monocular depth and an empty depth frame are taken from the map: :meth:`_map_depth` waits)
        beside = self.cfg.overlap_stages and not self.variant.window and self.depth_source is None
        self.feed = MapFeed(self.gmap, beside, self._timed) if self.gmap is not None else None

    def wait_for_map(self, raise_errors: bool = True) -> None:
        """Until the map has taken in every committed frame (:class:`~rrto_slam.mapping.feed.MapFeed`)."""
        if self.feed is not None:
            self.feed.wait(raise_errors)

    smoother = _backend_part("smoother", "The back end's fixed-lag smoother (None without the factor graph).")
    landmark_front = _backend_part("front", "The feature landmarks' front end (None where they do not run).")
    loops = _backend_part("loops", "The back end's loop closer (None where loop closure does not run).")

    def use_features(self, source) -> bool:
        """Keyframe features from ``source``'s frames, for the landmarks and the bundle adjustment
        (:meth:`Backend.start_features`); whether they are found."""
        return self.backend.start_features(source, self.depth)

    # -- checkpoints ----------------------------------------------------------------------------------------------
    def state(self) -> dict:
        """What a checkpoint stores: the records, the models, the smoother and the bookkeeping."""
        self.wait_for_map()
        return {key: getattr(self, key) for key in self.STATE_KEYS}

    @classmethod
    def restore(cls, camera: Intrinsics, cfg: Config, n_frames: int | None, depth: str, state: dict) -> Tracker:
        tracker = cls.__new__(cls)
        tracker.cam, tracker.cfg, tracker.variant = camera, cfg, cfg.stages
        tracker.depth, tracker.n_frames = depth, n_frames
        tracker.device = torch.device(cfg.device)
        tracker.forward_solver = track_pose
        tracker.counts = {**dict.fromkeys(cls.COUNTS, 0), **state["counts"]}  # a count newer than the checkpoint
        tracker.backend = Backend(camera, cfg, tracker.variant, tracker.counts, tracker._timed)
        for key in cls.STATE_KEYS:
            if key != "counts":  # "between" and "landmark_front": newer than some checkpoints
                setattr(tracker, key, state[key] if key not in NEWER else state.get(key, NEWER[key]))
        tracker._threads()
        return tracker

    # -- one frame ------------------------------------------------------------------------------------------------
    def step(self, frame, position: int | None = None, lookahead=None) -> FrameRecord:
        """Track, commit and map one frame (``position``: its place in the source). ``lookahead(n)``: the next n
        (position, rgb) pairs of the sequence, which the monocular initialisation pairs frame 0 with."""
        t0 = time.perf_counter()
        k = len(self.records)
        rgb = torch.from_numpy(frame.rgb).to(self.device)  # the frame's one upload; the host keeps frame's arrays
        sensor = self._sensor_depth(frame)
        depth = torch.from_numpy(sensor).to(self.device) if sensor is not None else None
        promoted = None  # a frame first tracked as one between keyframes that moved too far: its estimate
        if k > 0 and len(self._since_keyframe()) < self.cfg.keyframe_every - 1:
            between = self._step_between(frame, position, rgb, depth, t0)
            if not self._moved_too_far(between):
                return between
            self.between.pop()
            self.counts["between_frames"] -= 1
            self.counts["promoted_keyframes"] += 1
            promoted = None if between.failed else between.delta
        features_job = self.backend.keyframe_features(position, self.beside)  # beside the tracking (or None)
        rec = FrameRecord(frame.index, k + len(self.between) if position is None else position, frame.timestamp,
                          identity_pose(), identity_pose().float(), rgb, depth, gt_c2w=frame.pose_c2w,
                          turn_rate_deg_s=frame.turn_rate)
        init = features = None
        need_local = self.n_frames is None or k < self.n_frames - 1 or (k > 0 and self.variant.needs_confidence)
        # with a sensor, frame k's local model depends on frame k alone: fitted beside its tracking
        local_job = self.beside.run(self._fit_local, rgb, sensor) if (
            need_local and k > 0 and self.depth_source is None and depth is not None) else None
        if k == 0:
            rec.update(tracking_loss=0.0, iterations=0, converged=True)
        else:
            init, rec.gate = self.backend.warm_start(self.records[-1])
            since = [r for r in self._since_keyframe() if not r.failed]
            # a further start: this frame's own estimate against the same keyframe, else the frame before's (one
            # frame short of this one)
            extra = promoted if promoted is not None else since[-1].delta if since else None
            res, features = self._track_forward(frame, rec, rgb, depth, init, extra)
            if rec.feature_inliers is not None:
                self.counts["feature_starts"] += rec.feature_start
            self.counts["turned_starts"] += res.turned_deg > 0
        prev = self.records[-1] if self.records else None
        lift_depth = self._lift_depth(frame, rec, lookahead, sensor)
        if need_local:  # the last frame's local model is only needed for its backward tracking
            self._set_local(local_job.result() if local_job is not None else self._fit_local(rgb, lift_depth), rec)
        confidence_job = None
        if k > 0 and rec.failed:
            rec.update(confidence=0.0, c=0.0)  # unreliable: no between factor, no warm start, no window weight
        elif k > 0 and self.variant.needs_confidence:  # the backward solve reads nothing the map's update writes
            confidence_job = self.beside.run(self.backend.confidence, self.local, rec.delta, init, prev, rec, features)
        rec.map_pose = rec.pose.float()
        self._commit(rec, lift_depth, need_local)
        if confidence_job is not None:
            rec.confidence = confidence_job.result()
        self.backend.insert(k, rec)
        if features_job is not None:
            self.backend.add_features(k, self.records, features_job.result())
        if k > 0 and self.variant.window and self.gmap is not None:
            self.backend.refine(self.records, self.gmap, self.local.median_depth, self.beside.executor())
        self.backend.close_loops(self.records, self.gmap, self.local if need_local else None, self._fit_local)
        rec.update(ms=(time.perf_counter() - t0) * 1000)
        return rec

    def _since_keyframe(self) -> list[FrameRecord]:
        """The frames tracked since the last keyframe (``keyframe_every`` > 1), in order."""
        n = len(self.between)
        while n and self.between[n - 1].anchor == len(self.records) - 1:
            n -= 1
        return self.between[n:]

    def _track_forward(self, frame, rec: FrameRecord, rgb: Tensor, depth: Tensor | None, init: Tensor,
                       extra: Tensor | None = None):
        """docs/design.md section 1, step 2: ``frame`` tracked against the latest local model (the last
        keyframe's) from ``init``, with
        the feature estimate and ``extra`` as further candidate starts; the outcome goes into ``rec``. Returns the
        solve's result and the feature estimate."""
        with self._timed("tracking"):
            features = self._feature_estimate(frame.rgb, rec)
            candidates = [torch.from_numpy(features.delta)] if features is not None else []
            if extra is not None:
                candidates.append(extra)
            res, retried, failed = track_checked(self.forward_solver, self.local, self.cam, rgb, depth, init,
                                                 self.cfg.tracking, self.cfg.backend, candidates,
                                                 self.cfg.compiled_kernels)
            self.counts["retries"] += retried
            self.counts["failures"] += failed
        rec.update(delta=res.delta, pose=res.delta @ self.records[-1].pose, tracking_loss=res.loss,
                   iterations=res.iters, converged=res.converged, retried=retried, failed=failed,
                   turned_start_deg=res.turned_deg)
        if rec.feature_inliers is not None:
            rec.feature_start = features is not None and res.from_candidate == 1
        return res, features

    def _step_between(self, frame, position: int | None, rgb: Tensor, depth: Tensor | None, t0: float) -> FrameRecord:
        """A frame between keyframes: tracked against the last keyframe's local model, from the frame before's
        estimate (identity after the keyframe) or the feature estimate where it fits better; no backward solve,
        window, graph or map. Its pose follows the keyframe's (:meth:`frames`)."""
        rec = FrameRecord(frame.index, len(self.records) + len(self.between) if position is None else position,
                          frame.timestamp, identity_pose(), identity_pose().float(), None, gt_c2w=frame.pose_c2w,
                          anchor=len(self.records) - 1, turn_rate_deg_s=frame.turn_rate)
        since = [r for r in self._since_keyframe() if not r.failed]
        self._track_forward(frame, rec, rgb, depth, since[-1].delta if since else identity_pose())
        rec.gate = "previous" if since else "identity"
        self.counts["between_frames"] += 1
        self.between.append(rec)
        rec.update(ms=(time.perf_counter() - t0) * 1000)
        return rec

    def _moved_too_far(self, rec: FrameRecord) -> bool:
        """Whether a frame tracked between keyframes becomes a keyframe (``keyframe_px``): its solve failed, or its
        motion from the keyframe moves the image by more than ``keyframe_px`` pixels of a 160-pixel-wide one."""
        if not self.cfg.keyframe_px:
            return False
        if rec.failed:
            return True
        moved = step_pixels(se3_log(rec.delta), self.cam.focal, self.local.median_depth)
        return moved > self.cam.pixels_of_width(self.cfg.keyframe_px, KEYFRAME_PX_WIDTH)

    def frames(self) -> list[FrameRecord]:
        """Every tracked frame in source order: the keyframes and the frames between them, each of those at its
        tracked transition composed with its keyframe's current pose (refined since it was tracked)."""
        for r in self.between:
            r.pose = r.delta @ self.records[r.anchor].pose
        if not self.between:
            return list(self.records)
        return sorted(self.records + self.between, key=lambda r: r.position)

    def _sensor_depth(self, frame) -> np.ndarray | None:
        """The frame's sensor depth for tracking; None on monocular input, and for a depth frame without a single
        valid pixel (then tracked on colour alone)."""
        sensor = frame.depth if self.depth == "sensor" else None
        if sensor is not None and not valid_mask(sensor).any():
            log.warning("%s; frame %d is tracked on colour alone", _no_depth(frame), frame.index)
            sensor = None
        return sensor

    def _lift_depth(self, frame, rec: FrameRecord, lookahead, sensor: np.ndarray | None) -> np.ndarray:
        """The depth frame k's local model and map insertion lift from (``sensor``: :meth:`_sensor_depth`'s)."""
        if self.depth_source is not None:
            return self._monocular_depth(frame.rgb, rec, lookahead)
        return sensor if sensor is not None else self._map_depth(rec.pose, frame)

    def _fit_local(self, rgb: Tensor, lift_depth: np.ndarray) -> LocalModel:
        with self._timed("local_model"):
            measured = valid_mask(lift_depth)
            filled = torch.from_numpy(fill_invalid(lift_depth, measured)).to(self.device)
            return build_local_model(rgb, filled, self.cam, self.cfg.local, self.cfg.backend,
                                     torch.from_numpy(measured).to(self.device)
                                     if self.cfg.tracking.measured_depth_only else None, self.cfg.compiled_kernels)

    def _set_local(self, local: LocalModel, rec: FrameRecord) -> None:
        self.local = local
        rec.update(local_fit_iters=local.iters, local_psnr=local.psnr)

    def _commit(self, rec: FrameRecord, lift_depth: np.ndarray, need_local: bool) -> None:
        """docs/design.md section 1, step 5: append the record (older frames' depth is dropped: the window no
        longer reaches them) and grow the global model from the frame."""
        self.records.append(rec)
        keep = max(self.cfg.window.size, 2)
        if len(self.records) > keep:
            self.records[-keep - 1].depth = None
        if self.gmap is None:
            rec.update(inserted=0, gaussians=0)
            return
        local = self.local.cloud if need_local else None  # frame k's own fitted local model
        depth = torch.from_numpy(np.where(valid_mask(lift_depth), lift_depth, 0)).float().to(self.device)
        self.feed.add(rec, [(r.rgb, r.map_pose) for r in self.records], depth, local)  # replayed at the map's poses

    def _map_depth(self, pose: Tensor, frame) -> np.ndarray:
        """Depth for the local model of a frame whose sensor depth is empty: the global model's, rendered at the
        frame's committed pose where it covers the image."""
        self.wait_for_map()
        depth = self.gmap.depth_at(pose) if self.gmap is not None else None
        if depth is None or not valid_mask(depth).any():
            raise InputError(f"{_no_depth(frame)}, and " + ("the map does not cover the frame" if depth is not None
                             else "there is no map yet to take depth from (the first frame needs depth)"))
        return depth

    def _monocular_depth(self, rgb: np.ndarray, rec: FrameRecord, lookahead) -> np.ndarray:
        """Monocular input: the depth frame k's local model and map insertion use (:mod:`rrto_slam.depth.monocular`)."""
        render = None
        if self.gmap is not None and self.gmap.cloud is not None:
            render = lambda p: self.gmap.render_depth(p.float())  # noqa: E731
        history = [(r.rgb, r.pose) for r in self.records[-max(self.cfg.window.size, 2):]]
        median_depth = self.local.median_depth if self.local is not None else 1.0
        with self._timed("depth"):
            out, info = self.depth_source(rgb, rec.pose, history, render, median_depth,
                                          keyframes_ahead(lookahead, self.cfg.keyframe_every))
        rec.update(**info)
        return out

    def _feature_estimate(self, rgb: np.ndarray, rec: FrameRecord) -> FeatureEstimate | None:
        """The sparse-feature PnP estimate of ``Delta_{k-1->k}`` (variants with ``features``, on sensor depth: the
        reference frame's depth lifts its keypoints), a candidate start of both solves; ``None`` where there is
        none (``rec.feature_inliers`` says 0 where one was looked for)."""
        prev = self.records[-1]
        if not self.variant.features or prev.depth is None:
            return None
        est = feature_delta(to_host(prev.rgb), to_host(prev.depth), rgb, self.cam, self.cfg.features)
        rec.feature_inliers = est.inliers if est is not None else 0
        return est

    # -- after the last frame -------------------------------------------------------------------------------------
    def adjusts(self) -> bool:
        return self.backend.adjusts(self.depth)

    def bundle_adjust(self, source) -> dict | None:
        """The back end's bundle adjustment of the keyframes after the last frame (:meth:`Backend.bundle_adjust`)."""
        return self.backend.bundle_adjust(self.records, self.gmap, source, self.depth)

    # -- bookkeeping ----------------------------------------------------------------------------------------------
    @contextmanager
    def _timed(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t

    def transition_counts(self) -> dict:
        return {**self.counts, **self.backend.factor_counts()}

    def result(self) -> RunResult:
        self.wait_for_map()  # the last frames' rows: what the map inserted, its size
        recs = self.frames()
        poses_c2w = np.stack([invert(r.pose).numpy() for r in recs]) if recs else np.zeros((0, 4, 4))
        return RunResult(np.array([r.timestamp for r in recs]), poses_c2w, [r.gt_c2w for r in recs],
                         [r.to_row() for r in recs], deltas=[r.delta.numpy() if r.delta is not None else None
                                                             for r in recs],
                         confidences=[r.confidence for r in recs], keyframes=[r.keyframe for r in recs])


