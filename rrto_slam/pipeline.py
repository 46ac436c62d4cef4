"""The tracking loop: a source's frames through the :class:`~rrto_slam.tracker.Tracker`, the stages after the last
frame, and the run folder around it (docs/design.md sections 1 and 7).

:func:`track_sequence` starts a run, :func:`resume_run` continues one from its checkpoint; both end in
:func:`_run_loop`: frames read ahead on a thread of their own (:class:`FrameReader`), a checkpoint every
``checkpoint_every`` keyframes, Ctrl-C / SIGTERM honoured between frames, then the bundle adjustment (monocular
input) and the held-out views, and the run's files.
"""

from __future__ import annotations

import itertools
import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from rrto_slam.checkpoint import (
    CHECKPOINT_NAME,
    LoopState,
    load_checkpoint,
    restore_random_state,
    save_checkpoint,
)
from rrto_slam.config import DEPTH_HELP, Config, complete, parse_depth
from rrto_slam.data import FrameSource
from rrto_slam.devices import check_device
from rrto_slam.errors import DiskFullError, InputError, RrtoError
from rrto_slam.evaluation import evaluate_frames
from rrto_slam.novel_views import evaluate_views, is_held_out
from rrto_slam.progress import peak_rss_mb, progress_bar
from rrto_slam.records import FRAME_COLUMNS, RunResult  # noqa: F401 - FRAME_COLUMNS: frames.csv's, re-exported
from rrto_slam.run_folder import (  # noqa: F401 - read_frames_csv: re-exported for readers of a run's frames
    RunFolder,
    read_frames_csv,
    reopen_source,
    write_outputs,
    write_running,
)
from rrto_slam.stopping import deferred_stops, stop_point
from rrto_slam.tracker import Tracker

Tensor = torch.Tensor
log = logging.getLogger("rrto_slam")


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
    tracker.use_features(source)
    folder = RunFolder(out_dir).claim_new(overwrite) if out_dir is not None else None
    return _run_loop(source, tracker, LoopState(), folder, progress, on_frame)


def frame_rate(source: FrameSource) -> float | None:
    """Frames per second of the sequence as tracked (after ``--stride``): the median timestamp step's inverse."""
    steps = np.diff(source.timestamps)
    steps = steps[steps > 0]
    return float(1.0 / np.median(steps)) if len(steps) else None


def _hint_keyframes(source: FrameSource, cfg: Config) -> None:
    """A long sequence at video rate tracked frame by frame: say that keyframes are faster."""
    rate = frame_rate(source)
    if cfg.keyframe_every == 1 and rate is not None and rate >= 20 and len(source) > 100:
        every = max(2, round(rate / 6))
        log.info("%d frames at %.0f fps tracked frame by frame: --keyframe-every %d (or --stride %d) is about three "
                 "times faster", len(source), rate, every, every)


def _hint_rolling_shutter(source: FrameSource) -> None:
    """A camera known to have a rolling shutter, tracked as a global one: say how to rectify it."""
    if source.known_readout and not source.readout:
        log.info("%s: its camera has a rolling shutter; --rolling-shutter %g rectifies every frame for the turn during "
                 "its readout", source.path, source.known_readout)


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
    tracker.use_features(source)
    restore_random_state(state)
    log.info("resuming %s at source position %d of %d (%s)", run_dir, state["loop"].next_position, len(source),
             source.describe())
    return _run_loop(source, tracker, state["loop"], folder, progress, on_frame)


def _run_loop(source: FrameSource, tracker: Tracker, loop: LoopState, folder: RunFolder | None,
              progress: bool, on_frame=None) -> RunResult:
    """Track from ``loop.next_position`` to the end of ``source``, then write the outputs; ``folder`` (locked) is
    released at the end, however the run ends."""
    t_start = time.perf_counter() - loop.elapsed
    resumed_at = loop.next_position  # 0 for a new run
    complete = False
    try:
        if folder is not None:
            write_running(folder, source, tracker.cfg)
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
            stop = write_outputs(folder, source, tracker.cfg, result, tracker.gmap) or stop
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


# the bundle adjustment's seconds per second of keyframe feature detection during tracking: 1.8-2.4 on the 7-Scenes
# video with no options, 1.8-2.5 on the synthetic self-calibration videos (`stage_seconds` in run.json)
BUNDLE_PER_FEATURE_SECOND = 2.2


def _track_frames(source: FrameSource, tracker: Tracker, loop: LoopState, folder: RunFolder | None,
                  progress: bool, t_start: float, on_frame=None) -> tuple[str, BaseException | None, str | None]:
    """The loop over the source's frames: ``("complete", None, None)``, or the status, the exception that ended it
    and what run.json says of it."""
    cfg = tracker.cfg
    adjusts = tracker.adjusts()

    def bundle_left() -> float:
        """The bundle adjustment's estimated seconds, from the keyframe features found so far: the stage matches
        them and solves over their tracks (where none are found during tracking, none is estimated)."""
        return BUNDLE_PER_FEATURE_SECOND * tracker.timings["features"] / max(len(tracker.records), 1) * len(source)

    bar = progress_bar(len(source), progress, initial=loop.next_position, after=bundle_left if adjusts else None)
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
                if tracker.loops is not None:
                    postfix["loops"] = len(tracker.loops.edges)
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
    if tracker.loops is not None:
        result.summary["loops"] = tracker.loops.summary()
    if getattr(tracker.depth_source, "init_pair", None) is not None:
        result.summary["initial_pair"] = tracker.depth_source.init_pair
    result.summary.update({key: value for key, value in finals.items() if value is not None})
    result.summary.update(evaluate_against_reference(result))
    return result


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
