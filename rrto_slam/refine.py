"""``rrto-slam refine``: the scene a 3DGS user wants, trained on a finished run's tracked frames.

Tracking builds its map at the tracking resolution. Refinement trains Gaussians on the run's tracked frames at
another resolution (default: the input's native size) with 3DGS's schedule: Adam with the position learning rate
decayed exponentially over the run, densification by screen-space gradient (clone small, split large) and pruning
of faint Gaussians during the first half, periodic opacity resets, and the spherical-harmonic degree raised by one
every ``sh_every`` iterations. It renders with the same :func:`rrto_slam.render.render` as tracking.

The starting model: for an input with depth, each tracked frame's depth lifted at the new resolution where the
model so far does not explain it (the tracking map's insertion rule), one Gaussian per ``lift_stride`` pixels; for an
input without depth, the run's own map. ``poses="joint"`` also refines the training frames' poses (the first one
stays: it fixes the gauge); held-out views are never trained on and are scored as ``track --eval-views`` scores them,
at the new resolution. The output is a run folder of its own (``gaussians.ply`` with its SH bands, the trajectory,
``frames.csv`` of the tracking run, ``run.json`` with the training curve, ``novel_views/``), checkpointed every
``checkpoint_every`` iterations and resumable.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from rrto_slam import __version__
from rrto_slam.camera import Intrinsics
from rrto_slam.checkpoint import STATE_CLASSES, decode_checkpoint
from rrto_slam.config import Config, MappingConfig, RefineConfig, config_from_dict, validate
from rrto_slam.depth import fill_invalid, valid_mask
from rrto_slam.errors import DiskFullError, InputError, RrtoError
from rrto_slam.evaluation import align_trajectory, evaluate_frames
from rrto_slam.file_interface import (
    read_gaussian_frames,
    read_gaussian_ply,
    write_gaussian_ply,
    write_text_atomic,
    write_tum_trajectory,
)
from rrto_slam.geometry import invert, se3_exp
from rrto_slam.losses import psnr
from rrto_slam.mapping.global_map import GlobalMap, to_world
from rrto_slam.novel_views import evaluate_views
from rrto_slam.progress import peak_rss_mb, progress_bar
from rrto_slam.run_folder import (
    CHECKPOINT,
    FRAMES_CSV,
    GAUSSIANS,
    RUN_JSON,
    TRAJECTORY,
    RunFolder,
    reopen_source,
    source_spec,
)
from rrto_slam.state import class_table, encode, load_state, save_state
from rrto_slam.stopping import deferred_stops, stop_point

Tensor = torch.Tensor
log = logging.getLogger(__name__)

DEFAULT_ITERS = 3000
REFINED = "refined"  # the folder, inside a tracking run, that `refine` writes by default
CHECKPOINT_FORMAT = 2  # 2: the plain state format (:mod:`rrto_slam.state`); 1: pickled
CURVE_EVERY = 10  # iterations between points of run.json's training curve
# memory a refinement needs: the process itself (PyTorch, Numba), each Gaussian (parameters, gradients, Adam's moments,
# the projection's and compositor's buffers) and each pixel of the refined size (the render, its loss and their
# gradients; the frames held in memory at 12 bytes a pixel). On 7-Scenes dev the peaks were 0.57 GB (41,603
# Gaussians at 160x120) and 1.45 GB (808,925 at 640x480), which these fit with a margin of about 1.5
BYTES_BASE = 600 * 2**20
BYTES_PER_GAUSSIAN = 1000
BYTES_PER_SH_COEFFICIENT = 4 * 3 * 4
BYTES_PER_PIXEL = 2000


@dataclass
class RefineState:
    """Where a refinement stands (what its checkpoint holds beyond the settings)."""

    iteration: int = 0
    curve: list[dict] = field(default_factory=list)
    elapsed: float = 0.0
    rng: dict | None = None  # the frame-order generator's state
    order: list[int] = field(default_factory=list)  # training-frame indices left in the current pass
    pose_opt: dict | None = None  # --poses joint: the pose optimiser's state
    start: dict = field(default_factory=dict)  # the starting model: how it was made, its size, the seconds it took


REFINE_CLASSES = {**STATE_CLASSES, **class_table(RefineState)}  # what a refinement's checkpoint may hold


@dataclass
class _Setup:
    run_dir: Path
    meta: dict
    cfg: Config  # the tracking run's settings
    settings: RefineConfig
    source: object  # the input at the refined resolution
    camera: Intrinsics
    positions: list[int]  # source position of each training frame
    poses: list[Tensor]  # world-to-camera of each training frame (the starting ones)
    timestamps: np.ndarray
    held: list[int]
    poses_note: str


def parse_refine_resolution(text: str) -> tuple[int, int] | None:
    """``native`` (None) or ``WxH``."""
    if text == "native":
        return None
    from rrto_slam.data.sources import parse_resolution

    return parse_resolution(text)


def refine_run(run_dir: str | Path, out_dir: str | Path, settings: RefineConfig | None = None, progress: bool = True,
               overwrite: bool = False) -> dict:
    """Refine the finished run in ``run_dir`` into the run folder ``out_dir``; returns its run.json document."""
    settings = settings or RefineConfig(iters=DEFAULT_ITERS)
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if out_dir.resolve() == run_dir.resolve():
        raise InputError(f"{out_dir}: refine writes a run folder of its own; give --out another folder")
    folder = RunFolder(out_dir)
    folder.check_new(overwrite)
    setup = _prepare(run_dir, settings)
    t0 = time.perf_counter()
    frames = [setup.source[p] for p in setup.positions]  # read once: a frame that fails to load touches nothing
    gmap, pose_deltas, start = _starting_model(setup, frames)
    start.update(gaussians=len(gmap), seconds=round(time.perf_counter() - t0, 2))
    folder.claim_new(overwrite)
    images = [torch.from_numpy(f.rgb) for f in frames]
    del frames  # the depth maps are not needed any more
    return _train(setup, gmap, pose_deltas, RefineState(start=start), folder, progress, images)


def refine_after_tracking(run_dir: str | Path, settings: RefineConfig, progress: bool = True) -> dict:
    """``track`` / ``compare --refine-iters``: refine a run just tracked into ``RUN/refined`` (replaced if there)."""
    return refine_run(run_dir, Path(run_dir) / REFINED, settings, progress=progress, overwrite=True)


def resume_refine(out_dir: str | Path, progress: bool = True) -> dict:
    """Continue the refinement in ``out_dir`` from its checkpoint."""
    out_dir = Path(out_dir)
    folder = RunFolder(out_dir).claim_existing()
    try:
        path = out_dir / CHECKPOINT
        if not path.is_file():
            raise InputError(f"{out_dir}: no {CHECKPOINT} to resume from")
        data = load_state(path)
        if data.get("kind") != "refine":
            raise InputError(f"{path}: not a checkpoint of `rrto-slam refine` (a tracking run resumes with "
                             "`rrto-slam track --resume`)")
        if data.get("format") != CHECKPOINT_FORMAT or data.get("version") != __version__:
            raise InputError(f"{path}: written by rrto-slam {data.get('version')} (format {data.get('format')}); "
                             f"this is {__version__}: refine again")
        state = decode_checkpoint(path, data, ("run_dir", "settings", "gmap", "pose_deltas", "state", "torch_rng"),
                                  REFINE_CLASSES)
        setup = _prepare(Path(state["run_dir"]), state["settings"])
    except BaseException:
        folder.release()
        raise
    torch.set_rng_state(state["torch_rng"])
    log.info("resuming the refinement in %s at iteration %d of %d", out_dir, state["state"].iteration,
             setup.settings.iters)
    return _train(setup, state["gmap"], state["pose_deltas"], state["state"], folder, progress)


# -- set-up ---------------------------------------------------------------------------------------------------------
def _prepare(run_dir: Path, settings: RefineConfig) -> _Setup:
    run = RunFolder(run_dir)
    meta = run.meta()
    if meta["status"] != "complete":
        raise InputError(f"{run_dir}: the run is {meta['status']}; refine a complete run")
    if "refine" in meta:
        raise InputError(f"{run_dir}: a refined run; refine the tracking run it came from ({meta.get('refined_from')})")
    cfg = config_from_dict(meta["config"])
    cfg.refine = settings
    cfg.device = "cpu"  # refinement trains on the CPU kernels (the tracking run may have named another device)
    validate(cfg)
    if settings.iters < 1:
        raise InputError("refine: --iters must be at least 1")
    tracked_src = reopen_source(meta["source"])
    size = parse_refine_resolution(settings.resolution)
    w0 = tracked_src.native_intrinsics.width
    source = tracked_src.at_width(None if size is None else size[0])
    if size is not None and tuple(source.resolution) != tuple(size):
        raise InputError(f"--resolution {size[0]}x{size[1]}: the input is {w0}x{tracked_src.native_intrinsics.height}, "
                         f"so {size[0]} pixels wide is {source.resolution[0]}x{source.resolution[1]}; give that "
                         "(the aspect ratio stays)")
    ts, c2w = run.trajectory()
    index_to_position = {source.source_index(k): k for k in range(len(source))}
    positions = [index_to_position[i] for i in run.tracked_indices()]
    poses = [invert(torch.from_numpy(p)) for p in c2w]
    note = "tracked"
    if settings.poses_from == "reference":
        refs = source.frame_references()
        missing = [source.source_index(p) for p in positions if refs[p] is None]
        if missing:
            raise InputError(f"--poses-from reference: {len(missing)} tracked frames have no reference pose "
                             f"(source frames {missing[:5]}...)")
        ref_c2w = np.stack([refs[p] for p in positions])
        poses = [invert(torch.from_numpy(p)) for p in ref_c2w]
        note = "reference"
    return _Setup(run_dir, meta, cfg, settings, source, source.intrinsics, positions, poses, ts,
                  list(meta.get("held_out_positions", [])), note)


def estimate_memory(gaussians: int, width: int, height: int, sh_degree: int, frames: int) -> int:
    """Bytes a refinement of ``gaussians`` Gaussians at ``width`` x ``height`` needs, roughly (see the constants)."""
    sh = (sh_degree + 1) ** 2 - 1
    per_gaussian = BYTES_PER_GAUSSIAN + sh * BYTES_PER_SH_COEFFICIENT
    return BYTES_BASE + gaussians * per_gaussian + width * height * (BYTES_PER_PIXEL + 12 * frames)


def available_memory() -> int:
    """Bytes this process can still allocate without swapping (Linux's MemAvailable, else free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(gaussians: int, setup: _Setup) -> None:
    """Refuse, before anything is allocated, a refinement the machine's free memory would not hold."""
    w, h = setup.camera.width, setup.camera.height
    need = estimate_memory(gaussians, w, h, setup.settings.sh_degree, len(setup.positions))
    have = available_memory()
    if need > 0.9 * have:
        raise InputError(f"refine at {w}x{h}: about {_size(need)} needed for ~{gaussians:,} Gaussians "
                         f"and {len(setup.positions)} frames, {_size(have)} available; give a smaller "
                         "--resolution (or --set refine.lift_stride=N / refine.max_gaussians=N)")


def _size(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def _map_config(setup: _Setup) -> MappingConfig:
    s, m = setup.settings, setup.cfg.mapping
    return replace(m, lr_means=s.lr_means, lr_color=s.lr_color, lr_opacity=s.lr_opacity, lr_scale=s.lr_scale,
                   lr_quat=s.lr_quat, lambda_ssim=s.lambda_ssim, densify_grad=s.densify_grad,
                   prune_opacity=s.prune_opacity, max_gaussians=s.max_gaussians, densify_every=0, replay_iters=0)


def _starting_model(setup: _Setup, frames: list) -> tuple[GlobalMap, Tensor, dict]:
    """The model training starts from (see the module's docstring), the pose updates (zero) and how it was made;
    ``frames``: the training frames, in order."""
    cam, s = setup.camera, setup.settings
    gmap = GlobalMap(cam, _map_config(setup), setup.cfg.backend, setup.cfg.seed, setup.cfg.compiled_kernels)
    gmap.strategy.grad_scale = (cam.width / 2, cam.height / 2)  # 3DGS's threshold is in NDC units
    run_map = read_gaussian_ply(setup.run_dir / GAUSSIANS)
    if setup.source.has_depth and setup.meta.get("depth") == "sensor":
        tracked_w, tracked_h = setup.meta["source"]["resolution"]
        expected = len(run_map) * (cam.width * cam.height) / (tracked_w * tracked_h)  # at one Gaussian per pixel
        stride = s.lift_stride or max(1, math.ceil(math.sqrt(expected / s.max_gaussians)))
        check_memory(int(expected / stride**2), setup)
        for k, (frame, w2c) in enumerate(zip(frames, setup.poses)):
            if not valid_mask(frame.depth).any():
                continue
            # holes in the sensor's depth (black, shiny or distant surfaces) take their nearest measured depth: the
            # tracking map leaves them empty, and a held-out view would show them black
            depth = torch.from_numpy(fill_invalid(frame.depth))
            gmap.insert(torch.from_numpy(frame.rgb), depth, w2c.float(), k, stride)
        log.info("refine: %d Gaussians lifted from %d frames at %dx%d (one per %d pixels)", len(gmap),
                 len(setup.positions), cam.width, cam.height, stride**2)
        start = {"from": "lifted depth", "lift_stride": stride}
    else:
        check_memory(len(run_map), setup)
        born = read_gaussian_frames(setup.run_dir / GAUSSIANS)
        if setup.poses_note == "reference":  # the map moves and scales with the trajectory onto the reference
            run_map = _similarity_to_reference(run_map, setup)
        gmap.start_from(run_map.to(torch.float32), torch.from_numpy(born) if born is not None
                        else torch.zeros(len(run_map), dtype=torch.long))
        means_cam = run_map.means @ setup.poses[0][:3, :3].T.float() + setup.poses[0][:3, 3].float()
        gmap.extent = float(means_cam[:, 2].median())
        gmap.strategy.split_scale = 0.01 * gmap.extent
        start = {"from": "the run's map"}
    return gmap, torch.zeros(len(setup.positions), 6, dtype=torch.float64), start


def _similarity_to_reference(cloud, setup: _Setup):
    """The run's map carried by the Sim(3) that takes its tracked trajectory onto the reference."""
    _, tracked = RunFolder(setup.run_dir).trajectory()
    ref = np.stack([invert(p).numpy() for p in setup.poses])
    aligned = align_trajectory(tracked, ref, "sim3")
    t = aligned[0] @ np.linalg.inv(tracked[0])  # aligned_k = T tracked_k, T = [s R | t]
    scale = float(np.cbrt(np.linalg.det(t[:3, :3])))
    rigid = t.copy()
    rigid[:3, :3] /= scale
    scaled = cloud.clone()
    scaled.means = cloud.means * scale
    scaled.log_scales = cloud.log_scales + math.log(scale)
    return to_world(scaled, torch.from_numpy(rigid))


# -- training -------------------------------------------------------------------------------------------------------
def _means_lr(settings: RefineConfig, iteration: int, extent: float) -> float:
    """3DGS's exponential decay from lr_means to lr_means_final over the run (scaled by the scene extent)."""
    if settings.lr_means <= 0:
        return 0.0
    t = min(iteration / max(settings.iters, 1), 1.0)
    lo = max(settings.lr_means_final, 1e-12)
    return math.exp((1 - t) * math.log(settings.lr_means) + t * math.log(lo)) * extent


def _train(setup: _Setup, gmap: GlobalMap, pose_deltas: Tensor, state: RefineState, folder: RunFolder,
           progress: bool, frames: list[Tensor] | None = None) -> dict:
    """The training loop from ``state`` on; ``frames``: the training images (read here when not given)."""
    s = setup.settings
    complete = False
    try:
        _write_running(folder, setup)
        if frames is None:
            frames = [torch.from_numpy(setup.source[p].rgb) for p in setup.positions]
        rng = np.random.default_rng(setup.cfg.seed)
        if state.rng is not None:
            rng.bit_generator.state = state.rng
        joint = s.poses == "joint"
        pose_deltas = pose_deltas.clone().requires_grad_(joint)
        pose_opt = torch.optim.Adam([pose_deltas], lr=s.lr_pose) if joint else None
        if pose_opt is not None and state.pose_opt is not None:
            pose_opt.load_state_dict(state.pose_opt)
        bar = progress_bar(s.iters, progress, state.iteration, unit="it", desc="refining")
        t0 = time.perf_counter() - state.elapsed
        densify_until = int(s.densify_until * s.iters)
        stop = None
        try:
            with deferred_stops():  # Ctrl-C / SIGTERM stop between two iterations
                while state.iteration < s.iters:
                    stop_point()
                    it = state.iteration
                    if s.sh_degree:
                        gmap.set_sh_degree(min(s.sh_degree, it // s.sh_every))
                    for g in gmap.opt.param_groups:
                        if g["name"] == "means":
                            g["lr"] = _means_lr(s, it, gmap.extent)
                    if not state.order:
                        state.order = [int(k) for k in rng.permutation(len(frames))]
                    k = state.order.pop()
                    w2c = setup.poses[k].float()
                    if joint and k > 0:
                        w2c = se3_exp(pose_deltas[k]).float() @ w2c
                    loss, image = gmap.train_step(frames[k], w2c, extra=pose_opt)
                    if joint:
                        with torch.no_grad():
                            pose_deltas[0] = 0.0  # the gauge
                    state.iteration = it = it + 1
                    if s.densify_from <= it < densify_until and it % s.densify_every == 0:
                        gmap.densify()
                    if s.opacity_reset_every and it < densify_until and it % s.opacity_reset_every == 0:
                        gmap.reset_opacity()
                    if it % CURVE_EVERY == 0 or it == s.iters:
                        point = {"iteration": it, "loss": round(loss, 6),
                                 "psnr": round(psnr(image.clamp(0, 1), frames[k]), 3), "gaussians": len(gmap)}
                        state.curve.append(point)
                        bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{point['psnr']:.2f}", gaussians=len(gmap))
                    bar.update(1)
                    if s.checkpoint_every and it % s.checkpoint_every == 0 and it < s.iters:
                        state.elapsed = time.perf_counter() - t0
                        state.rng = rng.bit_generator.state
                        state.pose_opt = pose_opt.state_dict() if pose_opt is not None else None
                        _save_checkpoint(folder.path, setup, gmap, pose_deltas.detach(), state)
        except KeyboardInterrupt as exc:
            stop = exc
        except (RrtoError, RuntimeError, ValueError) as exc:  # e.g. out of memory: the scene so far is kept
            stop = exc
        finally:
            bar.close()
        elapsed = time.perf_counter() - t0
        poses = [p if k == 0 or not joint else se3_exp(pose_deltas[k].detach()) @ p for k, p in enumerate(setup.poses)]
        if stop is None:
            status = "complete"
        else:
            status = "interrupted" if isinstance(stop, KeyboardInterrupt) else "failed"
        doc = _summary(setup, gmap, poses, state, elapsed, status)
        if status == "failed":
            doc["error"] = f"at iteration {state.iteration + 1}: {type(stop).__name__}: {stop}"
        if stop is None and setup.held and s.score_views:
            tracked = dict(zip(setup.positions, poses))
            views = evaluate_views(gmap.cloud.detach(), setup.camera, [(p, setup.source[p]) for p in setup.held],
                                   tracked, setup.cfg, folder.path, gmap.extent)
            doc["novel_views"] = views
        _write_outputs(folder, setup, gmap, poses, doc)
        if status == "failed":
            kept = (f"; continue from its last checkpoint with `rrto-slam refine --resume {folder.path}`"
                    if (folder.path / CHECKPOINT).is_file() else "")
            raise RrtoError(f"refinement stopped {doc['error']}; the scene so far is in {folder.path}{kept}")
        if stop is not None:
            raise stop
        (folder.path / CHECKPOINT).unlink(missing_ok=True)
        complete = True
        return doc
    finally:
        folder.finish(state.iteration, complete)


def _summary(setup: _Setup, gmap: GlobalMap, poses: list[Tensor], state: RefineState, elapsed: float,
             status: str) -> dict:
    s, meta = setup.settings, setup.meta
    done = max(state.iteration, 1)
    refine = {**asdict(s), "width": setup.camera.width, "height": setup.camera.height,
              "iterations_done": state.iteration, "seconds": elapsed, "seconds_per_iteration": elapsed / done,
              "gaussians": len(gmap), "peak_rss_mb": peak_rss_mb(), "start": state.start, "curve": state.curve}
    doc = {"status": status, "error": None, "variant": meta.get("variant"), "refined_from": str(setup.run_dir),
           "refine": refine, "frames_total": meta.get("frames_total"), "frames_tracked": meta.get("frames_tracked"),
           "held_out": len(setup.held), "held_out_positions": setup.held, "depth": meta.get("depth"),
           "gaussians": len(gmap), "seconds_total": elapsed}
    refs = setup.source.frame_references()  # scored as the tracking run is: the trajectory may have moved
    gt = [refs[p] for p in setup.positions]
    if any(g is not None for g in gt):
        doc.update(evaluate_frames(np.stack([invert(p).numpy() for p in poses]), gt))
    return doc


def _write_running(folder: RunFolder, setup: _Setup) -> None:
    doc = {"status": "running", "variant": setup.meta.get("variant"), "refined_from": str(setup.run_dir),
           "source": source_spec(setup.source), "config": setup.cfg.to_dict(), "config_hash": setup.cfg.fingerprint()}
    write_text_atomic(folder.file(RUN_JSON), json.dumps(doc, indent=2) + "\n")


def _write_outputs(folder: RunFolder, setup: _Setup, gmap: GlobalMap, poses: list[Tensor], doc: dict) -> None:
    try:
        write_gaussian_ply(folder.file(GAUSSIANS), gmap.cloud, gmap.born.numpy())
        write_tum_trajectory(folder.file(TRAJECTORY), setup.timestamps, np.stack([invert(p).numpy() for p in poses]))
        write_text_atomic(folder.file(FRAMES_CSV), (setup.run_dir / FRAMES_CSV).read_text())
    except DiskFullError as exc:
        doc.update(status="failed", error=str(exc))
        raise
    finally:
        full = {**doc, "source": source_spec(setup.source), "config": setup.cfg.to_dict(),
                "config_hash": setup.cfg.fingerprint()}
        try:
            write_text_atomic(folder.file(RUN_JSON), json.dumps(full, indent=2) + "\n")
        except DiskFullError:
            pass


def _save_checkpoint(out_dir: Path, setup: _Setup, gmap: GlobalMap, pose_deltas: Tensor, state: RefineState) -> None:
    payload = {"kind": "refine", "format": CHECKPOINT_FORMAT, "version": __version__, "run_dir": str(setup.run_dir),
               "settings": setup.settings, "gmap": gmap, "pose_deltas": pose_deltas,
               "state": state, "torch_rng": torch.get_rng_state()}
    save_state(out_dir / CHECKPOINT, encode(payload, REFINE_CLASSES))
