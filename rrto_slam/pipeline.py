"""The progressive tracking loop (DESIGN section 1) and the run folder it writes.

For each frame k > 0: warm-start (step 4), track ``Delta_hat_{k-1->k}`` against the frozen local model of frame k-1
(step 2), build frame k's local model and track backwards against it for the confidence c_k (step 3), commit
``P_k = Delta_hat P_{k-1}`` (world-to-camera) and grow / replay-train the global model (step 5), then refine the
last |W| poses against the frozen global model, alternating with the fixed-lag smoother (step 6). Which of these
run is the variant's business (:mod:`rrto_slam.variants`). The stages are functions of their own modules; this file
only sequences them.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import logging
import platform
import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import __version__
from rrto_slam.camera import Intrinsics
from rrto_slam.checkpoint import (
    CHECKPOINT_NAME,
    LoopState,
    checkpoint_path,
    load_checkpoint,
    restore_random_state,
    save_checkpoint,
)
from rrto_slam.config import DEPTH_HELP, Config, complete, parse_depth
from rrto_slam.data import FrameSource
from rrto_slam.depth import fill_invalid, valid_mask
from rrto_slam.depth.monocular import make_depth_source
from rrto_slam.devices import check_device, identity_pose, to_host
from rrto_slam.errors import DiskFullError, InputError, RrtoError
from rrto_slam.evaluation import evaluate_frames
from rrto_slam.file_interface import format_timestamp, write_gaussian_ply, write_text_atomic, write_tum_trajectory
from rrto_slam.geometry import invert, rotation_angle, se3_log
from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.novel_views import evaluate_views, is_held_out
from rrto_slam.optimization.bundle import bundle_adjust
from rrto_slam.optimization.factor_graph import NoiseConfig, PoseSmoother
from rrto_slam.optimization.reliability import cycle_confidence, motion_prior, normaliser_floor
from rrto_slam.optimization.window import refine_window
from rrto_slam.progress import peak_rss_mb, progress_bar
from rrto_slam.records import FRAME_COLUMNS, FrameRecord
from rrto_slam.render import set_compiled_kernels
from rrto_slam.render.gaussians import GaussianCloud
from rrto_slam.run_folder import FRAMES_CSV, GAUSSIANS, RUN_JSON, TRAJECTORY, RunFolder, reopen_source, source_spec
from rrto_slam.stopping import deferred_stops, stop_point
from rrto_slam.tracking import (
    FeatureEstimate,
    LocalModel,
    TrackResult,
    build_local_model,
    feature_delta,
    photometric_fit,
    track_pose,
)
from rrto_slam.tracking.lm import step_pixels
from rrto_slam.variants import get_variant

Tensor = torch.Tensor
log = logging.getLogger("rrto_slam")
KEYFRAME_PX_WIDTH = 160  # ``keyframe_px`` counts pixels of an image this wide (Intrinsics.pixels_of_width)


@dataclass
class RunResult:
    """What a finished run produced: camera-to-world poses per tracked frame and summary figures."""

    timestamps: np.ndarray
    poses_c2w: np.ndarray
    gt_c2w: list[np.ndarray | None]
    rows: list[dict] = field(default_factory=list)
    deltas: list[np.ndarray | None] = field(default_factory=list)  # tracked Delta_hat_{k-1->k} (world-to-camera)
    confidences: list[float | None] = field(default_factory=list)  # c_k, where the variant computes it
    summary: dict = field(default_factory=dict)
    # per frame: a keyframe (``keyframe_every``); a frame between keyframes has its delta from its keyframe
    keyframes: list[bool] = field(default_factory=list)


def check_input(source: FrameSource, cfg: Config) -> None:
    """Everything that can be checked before the first frame is tracked, so bad input ends before any output."""
    if len(source) < 2:
        raise InputError(f"{source.path}: {len(source)} frame(s) to track (after --stride / --max-frames); "
                         "tracking needs at least 2")
    check_device(cfg.device)
    depth_mode(source, cfg)
    source.check_frames()  # every frame's files from their headers, not when the frame is reached
    if source.has_poses:
        source.reference_poses()  # reads and validates every reference pose now, not when its frame comes


def depth_mode(source: FrameSource, cfg: Config) -> str:
    """The depth source a run uses: ``sensor``, ``geometric`` or ``network:NAME`` (``auto``: sensor when the
    input has depth, else geometric)."""
    mode, _ = parse_depth(cfg.depth)
    if mode == "auto":
        return "sensor" if source.has_depth else "geometric"
    if mode == "sensor" and not source.has_depth:
        raise InputError(f"{source.path}: --depth sensor, but the input has no depth; {DEPTH_HELP}")
    return cfg.depth


def _package_versions() -> dict:
    import cv2
    import gtsam  # noqa: F401
    import numba

    versions = {"rrto_slam": __version__, "python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "numba": numba.__version__, "opencv": cv2.__version__}
    try:
        from importlib.metadata import version

        versions["gtsam"] = version("gtsam")
    except Exception:  # noqa: BLE001 - the version string is informational only
        pass
    return versions


def track_sequence(source: FrameSource, cfg: Config, out_dir: Path | None = None, progress: bool = True,
                   overwrite: bool = False, on_frame=None, **tracker_options) -> RunResult:
    """Run the pipeline over ``source`` and, with ``out_dir``, write the run folder (:mod:`rrto_slam.run_folder`).

    The run folder holds trajectory.txt (TUM, camera-to-world), gaussians.ply (3DGS layout), run.json and
    frames.csv, each written atomically once the run ends; while it runs, run.json says ``running`` and
    checkpoint.pt is renewed every ``cfg.checkpoint_every`` tracked frames (see :func:`resume_run`). A run that
    fails part-way keeps the frames tracked so far in those files, with run.json's ``status`` saying so. Every
    check of the input and the settings, and loading a depth network, come before the folder is touched; a folder
    holding a run is replaced only with ``overwrite``. ``tracker_options`` go to :class:`Tracker` (its solvers).
    ``on_frame(tracker, record, frame)`` is called after each tracked frame (``track --view`` updates its viewer).
    """
    if out_dir is not None:
        RunFolder(out_dir).check_new(overwrite)  # read-only: a refused folder is said before the slower checks
    check_input(source, cfg)
    _hint_keyframes(source, cfg)
    _hint_rolling_shutter(source)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    tracker = Tracker(source.intrinsics, cfg, n_frames=len(source), depth=depth_mode(source, cfg), **tracker_options)
    folder = RunFolder(out_dir).claim_new(overwrite) if out_dir is not None else None
    return _run_loop(source, tracker, LoopState(), folder, progress, on_frame)


def frame_rate(source: FrameSource) -> float | None:
    """Frames per second of the sequence as tracked (after ``--stride``): the median timestamp step's inverse."""
    steps = np.diff(source.timestamps)
    steps = steps[steps > 0]
    return float(1.0 / np.median(steps)) if len(steps) else None


def _hint_keyframes(source: FrameSource, cfg: Config) -> None:
    """A long sequence at video rate tracked frame by frame: say that keyframes are faster and, on the README's
    30 fps measurements, more accurate."""
    rate = frame_rate(source)
    if cfg.keyframe_every == 1 and rate is not None and rate >= 20 and len(source) > 100:
        every = max(2, round(rate / 6))
        log.info("%d frames at %.0f fps tracked frame by frame: --keyframe-every %d (or --stride %d) is about three "
                 "times faster, and more accurate on the README's 30 fps sequences", len(source), rate, every, every)


def _hint_rolling_shutter(source: FrameSource) -> None:
    """A camera known to have a rolling shutter, tracked as a global one: say how to rectify it."""
    if source.known_readout and not source.readout:
        log.info("%s: its camera has a rolling shutter; --rolling-shutter %g rectifies every frame for the turn during "
                 "its readout (README, Inputs)", source.path, source.known_readout)


def resume_run(run_dir: Path, progress: bool = True, on_frame=None) -> RunResult:
    """Continue the run in ``run_dir`` from its checkpoint (a run killed at any point, SIGKILL included).

    The source is reopened as the checkpoint describes it; the tracker, its optimisers, the smoother and every
    random generator continue where the checkpoint left them, so the run ends as an uninterrupted one would.
    """
    folder = RunFolder(run_dir).claim_existing()
    try:
        state = load_checkpoint(run_dir)
        source = reopen_source(state["source"])
    except BaseException:
        folder.release()
        raise
    cfg = complete(state["config"])  # a checkpoint written before a key existed
    try:
        check_device(cfg.device, f"{run_dir}: the run was tracked on")
    except InputError:
        folder.release()
        raise
    tracker = Tracker.restore(source.intrinsics, cfg, len(source), state["depth"], state["tracker"])
    restore_random_state(state)
    log.info("resuming %s at source position %d of %d (%s)", run_dir, state["loop"].next_position, len(source),
             source.describe())
    return _run_loop(source, tracker, state["loop"], folder, progress, on_frame)


def _run_loop(source: FrameSource, tracker: Tracker, loop: LoopState, folder: RunFolder | None,
              progress: bool, on_frame=None) -> RunResult:
    """Track from ``loop.next_position`` to the end of ``source``, then write the outputs; ``folder`` (locked) is
    released at the end, however the run ends."""
    set_compiled_kernels(getattr(tracker.cfg, "compiled_kernels", True))
    t_start = time.perf_counter() - loop.elapsed
    resumed_at = loop.next_position  # 0 for a new run
    complete = False
    try:
        if folder is not None:
            _write_running(folder, source, tracker.cfg)
        status, stop, error = _track_frames(source, tracker, loop, folder, progress, t_start, on_frame)
        finals: dict = {}
        if status == "complete":
            status, stop, error, finals = _final_stages(source, tracker, loop, folder, t_start)
        # the run's time: its frames and the bundle adjustment; the held-out views' scoring is timed apart
        elapsed = time.perf_counter() - t_start - (finals.get("novel_views") or {}).get("seconds", 0.0)
        result = _summarise(source, tracker, loop, status, error, elapsed, finals)
        if resumed_at:
            result.summary["resumed_at_position"] = resumed_at
        if folder is not None:
            stop = _write_outputs(folder, source, tracker, result) or stop
            result.summary["status"] = status = "failed" if isinstance(stop, DiskFullError) else status
        complete = status == "complete"
    finally:
        if folder is not None:
            folder.finish(len(tracker.records), complete)
    n = len(result.timestamps)
    if isinstance(stop, DiskFullError):
        kept = f"; its last checkpoint is kept: free space, then `rrto-slam track --resume {folder.path}`" \
            if folder.file(CHECKPOINT_NAME).is_file() else ""
        raise DiskFullError(stop.path, f"tracking stopped after {n} of {len(source)} frames{kept}")
    if status == "failed":
        error = result.summary["error"]
        raise RrtoError(f"tracking stopped after {n} of {len(source)} frames ({error}); "
                        f"the frames tracked so far are in {folder.path}" if folder is not None else error)
    if status == "interrupted":
        raise stop
    return result


def _track_frames(source: FrameSource, tracker: Tracker, loop: LoopState, folder: RunFolder | None,
                  progress: bool, t_start: float, on_frame=None) -> tuple[str, BaseException | None, str | None]:
    """The loop over the source's frames: ``("complete", None, None)``, or the status, the exception that ended it
    and what run.json says of it."""
    cfg = tracker.cfg
    bar = progress_bar(len(source), progress, initial=loop.next_position)
    current = None
    every = cfg.checkpoint_every if folder is not None else 0
    reader = FrameReader(source, background=cfg.overlap_stages)

    def tracked_after(position: int, n: int) -> list[int]:
        """The next n positions the loop tracks (not held out) after ``position``."""
        ahead = (p for p in range(position + 1, len(source)) if not (cfg.eval_views and is_held_out(p)))
        return list(itertools.islice(ahead, n))

    def lookahead(position: int, n: int) -> list:
        return [(p, reader.peek(p).rgb) for p in tracked_after(position, n)]

    try:
        with deferred_stops():  # Ctrl-C / SIGTERM stop the loop at its next step, not inside a kernel call
            for position in range(loop.next_position, len(source)):
                stop_point()
                if cfg.eval_views and is_held_out(position):
                    loop.held.append(position)
                    bar.update(1)
                    continue
                current = source.source_index(position)  # set before loading: a frame that fails to load is named
                frame = reader.take(position, then=next(iter(tracked_after(position, 1)), None))
                rec = tracker.step(frame, position, lambda n, p=position: lookahead(p, n))
                if on_frame is not None and rec.keyframe:
                    tracker.wait_for_map()  # the viewer shows the map with the frame in it
                    on_frame(tracker, rec, frame)
                bar.update(1)
                postfix = {"frame": frame.index, "ms": f"{rec.ms:.0f}", "loss": f"{rec.tracking_loss:.4f}"}
                if rec.c is not None:
                    postfix["c"] = f"{rec.c:.2f}"
                bar.set_postfix(**postfix)
                if every and rec.keyframe and len(tracker.records) % every == 0 and position + 1 < len(source):
                    state = LoopState(position + 1, list(loop.held), time.perf_counter() - t_start)
                    save_checkpoint(folder.path, tracker, state, source)
            tracker.wait_for_map()
    except (RrtoError, ValueError, RuntimeError) as exc:
        where = f"at source frame {current}: " if current is not None else ""
        return "failed", exc, f"{where}{type(exc).__name__}: {exc}"
    except KeyboardInterrupt as exc:
        return "interrupted", exc, type(exc).__name__
    finally:
        reader.close()
        tracker.wait_for_map(raise_errors=False)  # what is written next reads the map
        bar.close()
    return "complete", None, None


class FrameReader:
    """The loop's frames, each read once, in order: with ``background`` the next frame is read (decoded, undistorted,
    resized) on a thread of its own while the current one is tracked. Every read of the source goes through that one
    thread, one at a time, so a source that keeps state between reads (a video's decoder) sees the reads it would
    see without it; a frame that fails to load raises where the loop asks for it."""

    def __init__(self, source: FrameSource, background: bool):
        self.source = source
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrto-read") if background else None
        self._ahead: dict[int, Future] = {}  # position -> its read, started or done

    def _read(self, position: int) -> Future:
        if position not in self._ahead:
            if self._pool is not None:
                self._ahead[position] = self._pool.submit(self.source.__getitem__, position)
            else:
                done = Future()
                try:
                    done.set_result(self.source[position])
                except Exception as exc:  # raised where the frame is asked for, as a background read's would be
                    done.set_exception(exc)
                self._ahead[position] = done
        return self._ahead[position]

    def take(self, position: int, then: int | None = None) -> object:
        """Frame ``position``, no longer kept here; with ``then`` (the loop's next position) that frame's read
        starts in the background."""
        future = self._read(position)
        del self._ahead[position]
        if then is not None and self._pool is not None:
            self._read(then)
        return future.result()

    def peek(self, position: int) -> object:
        """Frame ``position``, kept for :meth:`take` (the monocular initialisation's look ahead)."""
        return self._read(position).result()

    def close(self) -> None:
        """Waits for a read still under way (the source is then left alone) and stops the thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _final_stages(source: FrameSource, tracker: Tracker, loop: LoopState, folder: RunFolder | None,
                  t_start: float) -> tuple[str, BaseException | None, str | None, dict]:
    """The stages after the last frame, where they apply: the bundle adjustment (monocular input) and the scores
    of the held-out views (``--eval-views``). Returns ``(status, stop, error, what run.json records of them)``.
    Both can take minutes, so every frame is checkpointed first: a run stopped while they run (Ctrl-C and SIGTERM
    at their next step, or SIGKILL) keeps its tracked poses, and ``track --resume`` runs only these stages."""
    views_apply = bool(loop.held) and tracker.gmap is not None
    if not (tracker.adjusts() or views_apply):
        return "complete", None, None, {}
    if folder is not None and tracker.cfg.checkpoint_every:
        state = LoopState(len(source), list(loop.held), time.perf_counter() - t_start)
        save_checkpoint(folder.path, tracker, state, source)
    finals, stage = {}, "the bundle adjustment"
    try:
        with deferred_stops():
            finals["bundle"] = tracker.bundle_adjust(source)
            if views_apply:
                stage = "the held-out views' scoring"
                tracked = {r.position: r.pose for r in tracker.frames()}
                t0 = time.perf_counter()
                finals["novel_views"] = evaluate_views(
                    tracker.gmap.cloud.detach(), source.intrinsics, [(p, source[p]) for p in loop.held], tracked,
                    tracker.cfg, folder.path if folder is not None else None, tracker.gmap.extent)
                finals["novel_views"]["seconds"] = time.perf_counter() - t0
    except KeyboardInterrupt as exc:
        resume = folder is not None and folder.file(CHECKPOINT_NAME).is_file()
        log.warning("%s was stopped: the poses are written as they stand%s", stage,
                    f"; `rrto-slam track --resume {folder.path}` runs it again" if resume else "")
        if finals.get("bundle") is None and tracker.adjusts():
            finals["bundle"] = {"applied": False}
        return "interrupted", exc, f"{type(exc).__name__} during {stage}", finals
    return "complete", None, None, finals


def _summarise(source: FrameSource, tracker: Tracker, loop: LoopState, status: str, error: str | None,
               elapsed: float, finals: dict) -> RunResult:
    """The run's summary (run.json); ``finals``: what :func:`_final_stages` recorded."""
    cfg, held = tracker.cfg, loop.held
    result = tracker.result()
    n = len(result.timestamps)
    result.summary = {
        "status": status, "error": error, "variant": cfg.variant, "frames_total": len(source),
        "frames_tracked": n, "frames_failed": len(source) - len(held) - n,
        "seconds_per_frame": elapsed / max(n, 1), "seconds_total": elapsed,
        "stage_seconds": tracker.timings, "peak_rss_mb": peak_rss_mb(),
        "gaussians": len(tracker.gmap) if tracker.gmap is not None else 0,
        "transitions": tracker.transition_counts(), "held_out": len(held), "held_out_positions": list(held),
        "depth": tracker.depth,
    }
    if getattr(tracker.depth_source, "init_pair", None) is not None:
        result.summary["initial_pair"] = tracker.depth_source.init_pair
    result.summary.update({key: value for key, value in finals.items() if value is not None})
    result.summary.update(evaluate_against_reference(result))
    return result


def _no_depth(frame) -> str:
    """Why a frame of a source with depth has none: an empty depth frame, or no depth frame at all."""
    if frame.depth_name is None:
        return f"{frame.name}: no depth frame is associated with the frame (none listed near its timestamp)"
    return f"{frame.depth_name}: the depth frame has no valid pixel"


def settle_pixels(cfg: Config, camera: Intrinsics) -> float:
    """When the window's alternation of photometric refinement and factor solve has settled, in pixels of the image
    tracked: once the factor solve moves no window pose by ``graph.settle_px`` pixels of an image
    ``tracking.tol_px_width`` wide (the rule of the tracker's stop: :func:`~rrto_slam.tracking.pose.pixel_tolerance`),
    or, with ``settle_px`` unset, by ``tracking.tol_px`` pixels of the image itself."""
    settle = cfg.graph.settle_px
    if settle is None:
        return cfg.tracking.tol_px
    return camera.pixels_of_width(settle, cfg.tracking.tol_px_width)


class Tracker:
    """The per-frame state machine of DESIGN section 1; :meth:`step` processes one frame.

    State: one :class:`~rrto_slam.records.FrameRecord` per tracked frame (poses, transitions, confidences, images,
    what happened to the frame), the local model of the latest frame, the global model and the smoother. The
    tracker is the only writer of poses; the map reads them from the records.
    """

    STATE_KEYS = ("records", "between", "gmap", "local", "smoother", "depth_source", "timings", "counts")
    COUNTS = ("warm_started", "fell_back", "between_factors", "weak_factors", "window_refinements", "retries",
              "failures", "turned_starts", "feature_starts", "between_frames", "promoted_keyframes")

    def __init__(self, camera: Intrinsics, cfg: Config, n_frames: int | None = None, depth: str = "sensor",
                 forward_solver=None, backward_solver=None):
        self.cam, self.cfg, self.variant = camera, cfg, get_variant(cfg.variant)
        self.depth = depth  # "sensor", "geometric" (the model and triangulation) or "network:NAME"
        self.n_frames = n_frames
        self.backend, self.device = cfg.backend, torch.device(cfg.device)  # :mod:`rrto_slam.devices`
        # the relative pose solvers (:func:`rrto_slam.tracking.track_pose`'s signature) of step 2 and step 3
        self.forward_solver = forward_solver or track_pose
        self.backward_solver = backward_solver or track_pose
        self.depth_source = make_depth_source(depth, camera, cfg)  # monocular input's depth; None with a sensor
        self.gmap = GlobalMap(camera, cfg.mapping, cfg.backend, cfg.seed) if cfg.mapping.enabled else None
        self.records: list[FrameRecord] = []  # the keyframes (every tracked frame with ``keyframe_every`` 1)
        self.between: list[FrameRecord] = []  # the frames between keyframes (``FrameRecord.anchor``)
        self.local = None
        self.smoother = None
        if self.variant.graph:
            g = cfg.graph
            noise = NoiseConfig(base_sigmas=list(g.base_sigmas), weak_scale=g.weak_scale, huber=g.huber)
            self.smoother = PoseSmoother(lag=cfg.window.size - 1, noise=noise, insert_threshold=g.insert_threshold)
        self.timings = {"depth": 0.0, "local_model": 0.0, "tracking": 0.0, "backward_tracking": 0.0, "mapping": 0.0,
                        "window": 0.0, "graph": 0.0, "bundle": 0.0}
        self.counts = dict.fromkeys(self.COUNTS, 0)
        self._pool: ThreadPoolExecutor | None = None  # the second thread of ``overlap_stages``, started on first use
        self._map_pool: ThreadPoolExecutor | None = None  # the map's own thread (:meth:`_maps_beside`)
        self._map_job: Future | None = None  # the frame the map is taking in there

    # -- checkpoints ----------------------------------------------------------------------------------------------
    def state(self) -> dict:
        """What a checkpoint stores: the records, the models, the smoother and the bookkeeping."""
        self.wait_for_map()
        return {key: getattr(self, key) for key in self.STATE_KEYS}

    @classmethod
    def restore(cls, camera: Intrinsics, cfg: Config, n_frames: int | None, depth: str, state: dict) -> Tracker:
        tracker = cls.__new__(cls)
        tracker.cam, tracker.cfg, tracker.variant = camera, cfg, get_variant(cfg.variant)
        tracker.depth, tracker.n_frames = depth, n_frames
        tracker.backend, tracker.device = cfg.backend, torch.device(cfg.device)
        tracker.forward_solver = tracker.backward_solver = track_pose
        for key in cls.STATE_KEYS:
            setattr(tracker, key, state.get(key, []) if key == "between" else state[key])  # "between": newer
        tracker.counts = {**dict.fromkeys(cls.COUNTS, 0), **tracker.counts}  # a count newer than the checkpoint
        tracker._pool = tracker._map_pool = tracker._map_job = None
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
        rec = FrameRecord(frame.index, k + len(self.between) if position is None else position, frame.timestamp,
                          identity_pose(), identity_pose().float(), rgb, depth, gt_c2w=frame.pose_c2w,
                          turn_rate_deg_s=frame.turn_rate)
        init = features = None
        need_local = self.n_frames is None or k < self.n_frames - 1 or (k > 0 and self.variant.needs_confidence)
        # with a sensor, frame k's local model depends on frame k alone: fitted beside its tracking
        local_job = self._beside(self._fit_local, rgb, sensor) if (
            need_local and k > 0 and self.depth_source is None and depth is not None) else None
        if k == 0:
            rec.update(tracking_loss=0.0, iterations=0, converged=True)
        else:
            init, rec.gate = self._warm_start()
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
            confidence_job = self._beside(self._confidence, rec.delta, init, prev, rec, features)
        rec.map_pose = rec.pose.float()
        self._commit(rec, lift_depth, need_local)
        if confidence_job is not None:
            rec.confidence = confidence_job.result()
        if self.smoother is not None:
            self._add_to_graph(rec)
        if k > 0 and self.variant.window and self.gmap is not None:
            self._refine(rec)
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
        """DESIGN step 2: ``frame`` tracked against the latest local model (the last keyframe's) from ``init``, with
        the feature estimate and ``extra`` as further candidate starts; the outcome goes into ``rec``. Returns the
        solve's result and the feature estimate."""
        with self._timed("tracking"):
            features = self._feature_estimate(frame.rgb, rec)
            candidates = [torch.from_numpy(features.delta)] if features is not None else []
            if extra is not None:
                candidates.append(extra)
            res, retried, failed = self._track_checked(rgb, depth, init, candidates)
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
            return build_local_model(rgb, filled, self.cam, self.cfg.local, self.backend,
                                     torch.from_numpy(measured).to(self.device)
                                     if self.cfg.tracking.measured_depth_only else None)

    def _set_local(self, local: LocalModel, rec: FrameRecord) -> None:
        self.local = local
        rec.update(local_fit_iters=local.iters, local_psnr=local.psnr)

    def _beside(self, fn, *args) -> Future:
        """``fn(*args)`` on the second thread (``overlap_stages``), else here and now; ``.result()`` either way.
        What runs there reads only what the caller's thread leaves alone until it asks for the result, and the
        kernels are deterministic, so the results do not depend on which thread runs what, or when."""
        pool = self._second_thread()
        if pool is None:
            done = Future()
            done.set_result(fn(*args))
            return done
        return pool.submit(fn, *args)

    def _second_thread(self) -> ThreadPoolExecutor | None:
        """The executor of ``overlap_stages`` (one thread, started on first use); None with it off."""
        if not self.cfg.overlap_stages:
            return None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrto-beside")
        return self._pool

    def _commit(self, rec: FrameRecord, lift_depth: np.ndarray, need_local: bool) -> None:
        """DESIGN step 5: append the record (older frames' depth is dropped: the window no longer reaches them) and
        grow the global model from the frame."""
        self.records.append(rec)
        keep = max(self.cfg.window.size, 2)
        if len(self.records) > keep:
            self.records[-keep - 1].depth = None
        if self.gmap is None:
            rec.update(inserted=0, gaussians=0)
            return
        local = self.local.cloud if need_local else None  # frame k's own fitted local model
        depth = torch.from_numpy(np.where(valid_mask(lift_depth), lift_depth, 0)).float().to(self.device)
        job = (rec, self._map_frames(), depth, local)
        if self._maps_beside():
            self.wait_for_map()  # one frame in flight at most, taken in order
            if self._map_pool is None:
                self._map_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrto-map")
            self._map_job = self._map_pool.submit(self._map_in, *job)
        else:
            self._map_in(*job)

    def _map_in(self, rec: FrameRecord, frames: list[tuple[Tensor, Tensor]], depth: Tensor,
                local: GaussianCloud | None) -> None:
        with self._timed("mapping"):
            rec.inserted = self.gmap.add_frame(frames, depth, local)
        rec.gaussians = len(self.gmap)

    def _maps_beside(self) -> bool:
        """Whether the map takes frame k in on a thread of its own while frame k+1 is tracked (``overlap_stages``):
        where nothing before the next frame's own map update reads the map, i.e. without the window refinement
        (which aligns to the map the frame has just updated) and with a depth sensor (monocular depth and a depth
        frame without a valid pixel are taken from the map, and :meth:`_map_depth` waits for it)."""
        return self.cfg.overlap_stages and not self.variant.window and self.depth_source is None

    def wait_for_map(self, raise_errors: bool = True) -> None:
        """Until the map has taken in every committed frame (:meth:`_maps_beside`); re-raises what stopped it
        (``raise_errors`` false: a run already ending on another error only waits)."""
        job, self._map_job = self._map_job, None
        if job is None:
            return
        if raise_errors:
            job.result()
        else:
            wait([job])

    def _map_frames(self) -> list[tuple[Tensor, Tensor]]:
        """What the global map replays: each committed frame's image at the pose the map holds it at."""
        return [(r.rgb, r.map_pose) for r in self.records]

    def _map_depth(self, pose: Tensor, frame) -> np.ndarray:
        """Depth for the local model of a frame whose sensor depth is empty: the global model's, rendered at the
        frame's committed pose where it covers the image."""
        self.wait_for_map()
        if self.gmap is None or self.gmap.cloud is None:
            raise InputError(f"{_no_depth(frame)}, and there is no map yet to take depth from (the first frame "
                             "needs depth)")
        rendered, alpha = self.gmap.render_depth(pose.float())
        depth = np.where(alpha > self.cfg.mapping.insert_alpha, rendered, 0).astype(np.float32)
        if not valid_mask(depth).any():
            raise InputError(f"{_no_depth(frame)}, and the map does not cover the frame")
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
                                          self._keyframes_ahead(lookahead))
        rec.update(**info)
        return out

    def _keyframes_ahead(self, lookahead):
        """``lookahead`` (the next n frames) narrowed to the frames that will be keyframes, every
        ``keyframe_every``-th: the monocular initial pair is searched among them, as at that multiple of the stride
        (at 30 fps the next 12 frames are too short a baseline)."""
        every = self.cfg.keyframe_every
        if lookahead is None or every <= 1:
            return lookahead

        def ahead(n: int) -> list:
            return lookahead(n * every)[every - 1::every]

        return ahead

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

    def _track_checked(self, rgb: Tensor, depth: Tensor | None, init: Tensor, candidates=()):
        """Forward tracking with failure handling (NaN / Inf, a rising loss, an implausible jump).

        A failed solve is retried once from identity with a smaller step (100x the Levenberg-Marquardt damping,
        a tenth of Adam's learning rate). If that fails too, the transition is kept as identity and marked failed;
        the caller gives it c = 0. Returns ``(result, retried, failed)``.
        """
        model, median_depth, splats = self.local.cloud, self.local.median_depth, self.local.measured
        res = self.forward_solver(model, self.cam, rgb, depth, init, self.cfg.tracking, self.backend, median_depth,
                                  splats, candidates=candidates)
        if self._plausible(res, model, rgb, init, median_depth):
            return res, False, False
        self.counts["retries"] += 1
        tc = self.cfg.tracking
        careful = dataclasses.replace(tc, lm_lambda=tc.lm_lambda * 100, lr=tc.lr / 10)
        eye = identity_pose()
        res = self.forward_solver(model, self.cam, rgb, depth, eye, careful, self.backend, median_depth, splats,
                                  candidates=candidates)
        if self._plausible(res, model, rgb, eye, median_depth):
            return res, True, False
        self.counts["failures"] += 1
        return TrackResult(eye, float("nan"), res.iters, False), True, True

    def _plausible(self, res, model, rgb: Tensor, init: Tensor, median_depth: float) -> bool:
        """Finite, no larger a step than ``tracking.max_jump_*``, and no worse a fit than the starting pose."""
        tc = self.cfg.tracking
        if not (np.isfinite(res.loss) and bool(torch.isfinite(res.delta).all())):
            return False
        step = res.delta @ invert(init)
        angle = float(np.degrees(rotation_angle(step[:3, :3].numpy())))
        if float(step[:3, 3].norm()) > tc.max_jump_trans * median_depth or angle > tc.max_jump_rot_deg:
            return False
        start = res.init_loss
        if start is None:
            start = photometric_fit(model, self.cam, rgb, init, self.backend, tc.min_alpha)
        return not (np.isfinite(start) and res.loss > tc.max_loss_rise * start + 1e-6)

    def _warm_start(self) -> tuple[Tensor, str]:
        """DESIGN step 4: the previous transition when the variant uses a prior (and, gated, it was reliable)."""
        prev = self.records[-1] if self.records else None
        if not self.variant.motion_prior or prev is None or prev.delta is None:
            return identity_pose(), "identity"
        init, used = motion_prior(prev.delta.numpy(), prev.confidence, self.cfg.reliability.tau_c,
                                  gated=self.variant.gate)
        self.counts["warm_started" if used else "fell_back"] += 1
        return torch.from_numpy(init), "prior" if used else "fallback"

    def _confidence(self, delta: Tensor, init: Tensor, prev: FrameRecord, rec: FrameRecord,
                    features: FeatureEstimate | None = None) -> float:
        """DESIGN step 3: track frame k-1 against frame k's own local model, independently of the forward solve:
        from identity (``reliability.backward_init``; or the inverse of the forward solve's start), never from the
        forward result; with a feature estimate, its inverse is the backward solve's candidate start too.

        c_k is the paper's cycle term ``c``; with a feature estimate, times how well the forward transition explains
        its PnP inliers against PnP's own pose (:meth:`FeatureEstimate.agreement`): both solves can settle in one
        wrong minimum near a shared start, which closes the cycle but leaves the features unexplained."""
        rel = self.cfg.reliability
        start = invert(init) if rel.backward_init == "inverse_init" else identity_pose()
        candidates = [invert(torch.from_numpy(features.delta))] if features is not None else []
        with self._timed("backward_tracking"):
            back = self.backward_solver(self.local.cloud, self.cam, prev.rgb, prev.depth, start,
                                        self._backward_tracking, self.backend, self.local.median_depth,
                                        self.local.measured, candidates=candidates)
        # the paper's variants keep its eps; those with the feature start floor it at a pixel's worth of translation
        eps_px = rel.eps_px if self.variant.features else 0.0
        eps = normaliser_floor(rel.eps, eps_px, self.local.median_depth, self.cam.focal)
        cc = cycle_confidence(delta.numpy(), back.delta.numpy(), rel.theta0_deg, eps)
        c = cc.c if np.isfinite(cc.c) else 0.0  # a backward solve that broke down vouches for nothing
        rec.update(c=c, e_t=cc.e_t, e_t_norm=cc.e_t_norm, e_r_deg=np.degrees(cc.e_r), backward_iters=back.iters)
        if features is not None:
            rec.feature_agreement = features.agreement(delta.numpy(), self.cam, rel.feature_sigma_px)
            c *= rec.feature_agreement
        rec.update(confidence=c)
        return c

    def _add_to_graph(self, rec: FrameRecord) -> None:
        k = len(self.records) - 1
        with self._timed("graph"):
            if k == 0:
                self.smoother.add_first(0, rec.pose.numpy())
                return
            confident = self.smoother.add_transition(k - 1, k, rec.delta.numpy(), rec.confidence, rec.pose.numpy())
            rec.factor = "between" if confident else "weak"
            self.counts["between_factors" if confident else "weak_factors"] += 1

    def _window_weights(self, window: list[FrameRecord]) -> list[float] | None:
        """Each transition's weight in L_cons: c_k, 1 (uniform; 0 where tracking failed), or None (no L_cons)."""
        if self.variant.consistency == "uniform":
            return [0.0 if r.failed else 1.0 for r in window[1:]]
        if self.variant.consistency == "confidence":
            return [float(r.confidence) for r in window[1:]]
        return None

    @property
    def _backward_tracking(self):
        """The tracking settings of the backward solve: the tracker's, with its stop at ``reliability.backward_tol_px``
        where that is set."""
        tol = self.cfg.reliability.backward_tol_px
        return self.cfg.tracking if tol is None else dataclasses.replace(self.cfg.tracking, tol_px=tol)

    @property
    def _window_tracking(self):
        """The tracking settings the window refinement runs with: the tracker's, its full-resolution depth weight
        ``window.lambda_depth_fine`` where that is set."""
        fine = self.cfg.window.lambda_depth_fine
        return self.cfg.tracking if fine is None else dataclasses.replace(self.cfg.tracking, lambda_depth_fine=fine)

    def _refine(self, rec: FrameRecord) -> None:
        """DESIGN step 6 over the last |W| poses: photometric refinement, alternating with the factor solve."""
        k = len(self.records) - 1
        s = max(0, k - self.cfg.window.size + 1)
        window = self.records[s:]
        weights = self._window_weights(window)
        rounds = self.cfg.graph.rounds if self.smoother is not None else 1
        iters = done = 0
        cloud = self.gmap.geometry_before(s) if self.cfg.window.older_geometry else self.gmap.cloud
        focal, settle_px = max(self.cam.fx, self.cam.fy), settle_pixels(self.cfg, self.cam)
        unit_px = self.cam.pixels_of_width(1.0, self.cfg.tracking.tol_px_width)  # frames.csv's pixel
        solved_px = []  # per round: the factor solve's largest image motion of a window pose, pixels
        while done < rounds:
            with self._timed("window"):
                res = refine_window(cloud, self.cam, [r.rgb for r in window], [r.depth for r in window],
                                    [r.pose for r in window], [r.delta for r in window[1:]], weights,
                                    self.cfg.window, self._window_tracking, self.backend, self.local.median_depth,
                                    self.cfg.reliability.eps, self._second_thread())
            iters += res.iters
            done += 1
            for r, p in zip(window[1:], res.poses[1:]):
                r.pose = p
            if self.smoother is not None:
                solve_px = 0.0  # the factor solve's largest image motion of a window pose, pixels
                with self._timed("graph"):
                    self.smoother.set_window(s, {s + j: p.numpy() for j, p in enumerate(res.poses)},
                                             self.cfg.graph.refine_sigmas)
                    for i, p in self.smoother.solve().items():
                        if s <= i <= k:
                            solved = torch.from_numpy(p)
                            step = se3_log(solved @ invert(self.records[i].pose))
                            solve_px = max(solve_px, step_pixels(step, focal, self.local.median_depth))
                            self.records[i].pose = solved
                solved_px.append(solve_px)
                if solve_px < settle_px:  # settled: another round would land where this one did
                    break
        if self.cfg.mapping.follow_refined:
            for i, r in enumerate(window[1:], start=s + 1):
                moved = r.pose.float()
                self.gmap.move_frame(i, r.map_pose, moved)
                r.map_pose = moved
        self.counts["window_refinements"] += 1
        rec.update(window_rounds=done, window_iters=iters, window_loss=res.loss_after)
        if solved_px:
            rec.update(graph_px=solved_px[0] / unit_px,
                       graph_px_last=solved_px[-1] / unit_px if len(solved_px) > 1 else None)

    # -- after the last frame -------------------------------------------------------------------------------------
    def adjusts(self) -> bool:
        """Whether :meth:`bundle_adjust` applies: monocular input, and a variant with ``bundle`` (or
        ``bundle.enabled`` true)."""
        enabled = self.cfg.bundle.enabled
        return self.depth != "sensor" and bool(enabled or (enabled is None and self.variant.bundle))

    def bundle_adjust(self, source: FrameSource) -> dict | None:
        """After the last frame, on monocular input for the variants with ``bundle`` (or with ``bundle.enabled`` true):
        every committed pose refined by a global bundle adjustment over SIFT feature tracks found at
        ``bundle.width`` (native by default); the map's Gaussians follow their frames (pose and depth scale).
        Returns what run.json records, ``None`` where the stage does not apply."""
        if not self.adjusts():
            return None
        with self._timed("bundle"):
            src = source.at_width(self.cfg.bundle.width)
            images = (src[r.position].rgb for r in self.records)
            try:
                res = bundle_adjust(images, [r.pose.numpy() for r in self.records], src.intrinsics,
                                    [r.confidence for r in self.records[1:]], self.cfg.bundle,
                                    camera_guessed=source.intrinsics_guessed)
            except (RuntimeError, ValueError, OSError) as exc:  # a solve GTSAM cannot factor, COLMAP's own errors:
                # the run's tracking stands, and keeps its outputs
                log.warning("bundle adjustment failed (%s: %s); the tracked poses stand", type(exc).__name__, exc)
                return {"applied": False, "error": f"{type(exc).__name__}: {exc}"}
            if res is None:
                return {"applied": False}
            for k, (r, new, scale) in enumerate(zip(self.records, res.poses, res.depth_scales)):
                new = torch.from_numpy(new)
                if self.gmap is not None:
                    self.gmap.move_frame(k, r.map_pose, new.float(), float(scale))
                r.pose, r.map_pose = new, new.float()
            # the frames between keep their transitions as tracked: scaling each by its keyframe's depth scale (the
            # median ratio over that frame's tracks) was tried and raised ATE on the 7-Scenes video
            # (docs/measurements.md, "Keyframes at 30 fps")
        return {"applied": True, **res.summary(), "size": list(src.resolution)}

    # -- bookkeeping ----------------------------------------------------------------------------------------------
    @contextmanager
    def _timed(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] += time.perf_counter() - t

    def transition_counts(self) -> dict:
        out = dict(self.counts)
        if self.smoother is not None:
            out["weak_factors"] = self.smoother.weak_factors
            out["between_factors"] = self.smoother.between_factors
        return out

    def result(self) -> RunResult:
        self.wait_for_map()  # the last frames' rows: what the map inserted, its size
        recs = self.frames()
        poses_c2w = np.stack([invert(r.pose).numpy() for r in recs]) if recs else np.zeros((0, 4, 4))
        return RunResult(np.array([r.timestamp for r in recs]), poses_c2w, [r.gt_c2w for r in recs],
                         [r.to_row() for r in recs], deltas=[r.delta.numpy() if r.delta is not None else None
                                                             for r in recs],
                         confidences=[r.confidence for r in recs], keyframes=[r.keyframe for r in recs])


def evaluate_against_reference(result: RunResult) -> dict:
    """:func:`rrto_slam.evaluation.evaluate_frames` of the run against its source's reference poses: the metrics
    over the frames that have one (eval's key names, ``evaluated_frames`` of ``frames``) and, where the variant
    computes c_k, its Spearman correlation with the error of each transition; nothing for a source without poses."""
    if all(g is None for g in result.gt_c2w):
        return {}
    key = [i for i, is_key in enumerate(result.keyframes) if is_key]
    if len(key) == len(result.gt_c2w) or not result.keyframes:
        return evaluate_frames(result.poses_c2w, result.gt_c2w, result.deltas, result.confidences)
    # with frames between keyframes: the trajectory over every frame, c_k against the keyframes' own transitions
    out = evaluate_frames(result.poses_c2w, result.gt_c2w)
    at_keys = evaluate_frames(result.poses_c2w[key], [result.gt_c2w[i] for i in key], [result.deltas[i] for i in key],
                              [result.confidences[i] for i in key])
    return {**out, **{k: v for k, v in at_keys.items() if k.startswith("confidence_spearman")}}


def _write_running(folder: RunFolder, source: FrameSource, cfg: Config) -> None:
    """Mark the folder as a run in progress."""
    doc = {"status": "running", "variant": cfg.variant, "source": source_spec(source), "config": cfg.to_dict(),
           "config_hash": cfg.fingerprint()}
    write_text_atomic(folder.file(RUN_JSON), json.dumps(doc, indent=2) + "\n")


def _write_outputs(folder: RunFolder, source: FrameSource, tracker: Tracker,
                   result: RunResult) -> DiskFullError | None:
    """Write the run's files. A full disk stops the outputs but not run.json (status ``failed``, if it still fits);
    the checkpoint goes only once everything is written. Returns the disk-full error, if one happened."""
    try:
        write_run(folder, source, tracker.cfg, result, tracker.gmap)
    except DiskFullError as exc:
        result.summary.update(status="failed", error=str(exc))
        try:
            write_text_atomic(folder.file(RUN_JSON), json.dumps(_run_doc(source, tracker.cfg, result), indent=2)
                              + "\n")
        except DiskFullError:
            pass
        return exc
    if result.summary["status"] == "complete":
        checkpoint_path(folder.path).unlink(missing_ok=True)
    return None


def write_run(folder: RunFolder, source: FrameSource, cfg: Config, result: RunResult, gmap: GlobalMap | None) -> None:
    if len(result.poses_c2w):
        write_tum_trajectory(folder.file(TRAJECTORY), result.timestamps, result.poses_c2w)
    if gmap is not None and gmap.cloud is not None:
        write_gaussian_ply(folder.file(GAUSSIANS), gmap.cloud, to_host(gmap.born))
    lines = [",".join(FRAME_COLUMNS)]
    for row in result.rows:
        lines.append(",".join(format_timestamp(row[c]) if c == "timestamp" else _fmt(row.get(c, ""))
                              for c in FRAME_COLUMNS))
    write_text_atomic(folder.file(FRAMES_CSV), "\n".join(lines) + "\n")
    write_text_atomic(folder.file(RUN_JSON), json.dumps(_run_doc(source, cfg, result), indent=2) + "\n")


def _run_doc(source: FrameSource, cfg: Config, result: RunResult) -> dict:
    return {**result.summary, "source": source_spec(source), "config": cfg.to_dict(),
            "config_hash": cfg.fingerprint(), "versions": _package_versions()}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_frames_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
