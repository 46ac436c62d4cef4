"""The ``rrto-slam`` command line: a thin shell over the library.

Errors the user can fix (bad paths, malformed files, impossible settings) end in one line on stderr and a
non-zero exit code (2 for bad input, 1 otherwise); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from rrto_slam import __version__
from rrto_slam.errors import RrtoError
from rrto_slam.stopping import Terminated
from rrto_slam.variants import VARIANTS

log = logging.getLogger("rrto_slam")

RAW_DEPTH_HELP = ("7-Scenes: depth as recorded, not registered to the colour camera (then the intrinsics and "
                  "reference poses are the depth camera's)")
ROLLING_SHUTTER_HELP = ("rolling-shutter readout time from the first row to the last (e.g. 0.025 for a Kinect v1): "
                        "each frame is rectified once for the camera's turn during its readout, measured from the "
                        "frames beside it (default 0: a global shutter)")


def _cmd_synth(args: argparse.Namespace) -> int:
    from rrto_slam.camera import parse_distortion
    from rrto_slam.synthetic import write_sequence

    distortion = parse_distortion(args.distortion) if args.distortion else None
    meta = write_sequence(args.out, args.frames, args.width, args.height, args.seed, args.motion,
                          video=not args.no_video, distortion=distortion, speed=args.speed, room=args.room,
                          texture=args.texture, rolling_shutter=args.rolling_shutter, overwrite=args.overwrite,
                          fov_deg=args.fov, fps=args.fps)
    print(json.dumps({"out": str(args.out), **meta}))
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    src = _open_input(args, args.stride, args.max_frames, args.resolution)
    src.check_frames()  # as `track` does before it starts: the frame count info gives is the one track finds
    first = src[0]
    print(json.dumps({
        "source": src.kind, "path": str(src.path), "frames": len(src), "resolution": list(src.resolution),
        "intrinsics": src.intrinsics.to_string(), "distortion": list(src.distortion) if src.distortion else None,
        "rolling_shutter_s": src.readout,
        "depth": src.has_depth,
        "depth_registered": src.registration is not None,
        "depth_source": "sensor" if src.has_depth else "geometric", "poses": src.has_poses,
        "first_timestamp": first.timestamp,
        "stride": src.stride, "choices": src.choices.summary() if src.choices is not None else None,
        "camera": src.camera_note or {"from": "given" if not src.intrinsics_guessed else "guess"},
    }))
    return 0


def _stride(text: str):
    """``--stride``: ``auto`` or a whole number of frames >= 1."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither auto nor a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: at least 1")
    return value


def _open_input(args: argparse.Namespace, stride: int, max_frames: int | None, resolution: str | None):
    """Open INPUT with the command line's stride, frame cap, resolution, intrinsics and distortion."""
    from rrto_slam.api import INPUT_OPTIONS, open_input

    return open_input(args.input, stride, max_frames, resolution,
                      **{k: getattr(args, k) for k in INPUT_OPTIONS if hasattr(args, k)})


def _track_config(args: argparse.Namespace, variant: str | None, source=None):
    """The run's config from the command line; with ``source``, as :func:`rrto_slam.api.config_for` picks it for
    that input (the monocular preset where no --config is given)."""
    from rrto_slam.api import SETTING_OPTIONS, config_for, make_config

    settings = {k: getattr(args, k, None) for k in SETTING_OPTIONS}
    if source is not None:
        return config_for(source, args.config, args.set or [], variant, **settings)
    return make_config(args.config, args.set or [], variant, **settings)


def _cmd_track(args: argparse.Namespace) -> int:
    from rrto_slam.errors import InputError
    from rrto_slam.pipeline import resume_run, track_sequence

    viewer = None
    if args.view:
        from rrto_slam.viewer import LiveViewer

        viewer = LiveViewer(args.view_host, args.view_port)
        print(f"rrto-slam: watch the run at {viewer.url}", flush=True)
    try:
        if args.resume is not None:
            from rrto_slam.api import TRACK_OPTIONS

            # the options that set what a run tracks: refused beside --resume, which continues a run with its own
            given = _given_options(args, (*TRACK_OPTIONS, "variant"))
            if args.input is not None or args.out is not None or args.overwrite or given:
                extra = f" (got {given[0]})" if given else ""
                raise InputError(f"--resume RUN continues RUN with its own input and settings; give --resume "
                                 f"alone{extra}")
            result = resume_run(args.resume, progress=not args.no_progress, on_frame=viewer)
            out = args.resume
        else:
            if args.input is None or args.out is None:
                raise InputError("track needs INPUT and --out RUN (or --resume RUN)")
            cfg = _track_config(args, args.variant)
            src = _open_input(args, cfg.stride, cfg.max_frames, cfg.resolution)
            cfg = _track_config(args, args.variant, src)
            log.info("input: %s", src.describe())
            if src.choices is not None:
                log.info("%s", src.choices.line())
            result = track_sequence(src, cfg, args.out, progress=not args.no_progress, overwrite=args.overwrite,
                                    on_frame=viewer)
            out = args.out
        _print_track_summary(result, out)
        settings = _run_refine_settings(out)
        if result.summary.get("status") == "complete" and settings.iters > 0:  # track --refine-iters N
            from rrto_slam.refine import REFINED, refine_after_tracking

            doc = refine_after_tracking(out, settings, progress=not args.no_progress)
            _print_refine_summary(doc, out / REFINED)
        if viewer is not None:
            from rrto_slam.viewer import serve_until_interrupted

            viewer.finish()
            serve_until_interrupted(f"rrto-slam: the run stays at {viewer.url} (Ctrl-C to stop)")
    finally:
        if viewer is not None:
            viewer.stop()
    return 0


def _given_options(args: argparse.Namespace, names: tuple[str, ...]) -> list[str]:
    """The flags among ``names`` the command line gave (not left at their defaults), as ``--flag``."""
    return [f"--{n.replace('_', '-')}" for n in names if getattr(args, n, None) not in (None, False, [])]


def _refine_settings(args: argparse.Namespace):
    """The refine section from ``--set refine.KEY=VALUE`` and refine's own options, over the defaults."""
    from rrto_slam.config import load_config
    from rrto_slam.refine import DEFAULT_ITERS

    overrides = [item for item in (args.set or []) if item.split("=", 1)[0].strip().startswith("refine.")]
    others = [item for item in (args.set or []) if item not in overrides]
    if others:
        from rrto_slam.errors import InputError

        raise InputError(f"refine: --set takes refine.KEY=VALUE only (the run keeps its own settings), got "
                         f"{others[0]!r}")
    for key, val in (("iters", args.iters), ("resolution", args.resolution), ("poses", args.poses),
                     ("sh_degree", args.sh_degree), ("poses_from", args.poses_from),
                     ("checkpoint_every", args.checkpoint_every)):
        if val is not None:
            overrides.append(f"refine.{key}={val}")
    cfg = load_config(None, [f"refine.iters={DEFAULT_ITERS}", *overrides])
    return cfg.refine


def _cmd_refine(args: argparse.Namespace) -> int:
    from rrto_slam.errors import InputError
    from rrto_slam.refine import REFINED, refine_run, resume_refine

    if args.resume is not None:
        if args.run is not None or args.out is not None:
            raise InputError("--resume RUN2 continues that refinement with its own settings; give it alone")
        doc = resume_refine(args.resume, progress=not args.no_progress)
        out = args.resume
    else:
        if args.run is None:
            raise InputError("refine needs a run folder (or --resume RUN2)")
        out = args.out if args.out is not None else args.run / REFINED
        doc = refine_run(args.run, out, _refine_settings(args), progress=not args.no_progress,
                         overwrite=args.overwrite)
    _print_refine_summary(doc, out)
    return 0


def _print_refine_summary(doc: dict, out: Path) -> None:
    r = doc["refine"]
    print(f"refined {doc['gaussians']:,} Gaussians at {r['width']}x{r['height']} over {r['iterations_done']} "
          f"iterations in {r['seconds']:.0f} s ({r['seconds_per_iteration']:.2f} s/iteration); outputs in {out}/")
    nv = doc.get("novel_views")
    if nv:
        print(f"held-out views: PSNR {nv['psnr']:.2f} dB, SSIM {nv['ssim']:.3f} over {len(nv['views'])} views")


def _print_track_summary(result, out: Path) -> None:
    s = result.summary
    print(f"tracked {s['frames_tracked']}/{s['frames_total']} frames in {s['seconds_total']:.1f} s "
          f"({s['seconds_per_frame']:.2f} s/frame, variant {s['variant']}); outputs in {out}/ "
          "(trajectory.txt, gaussians.ply, run.json, frames.csv)")
    if "ate_rmse" in s:
        print(f"ATE RMSE (Sim(3)-aligned): {s['ate_rmse']:.4f} m "
              f"= {s['ate_percent_of_path']:.2f} % of the {s['reference_path_length']:.2f} m reference path, "
              f"{evaluated_on(s)}")
    elif "evaluated_frames" in s:
        print(f"not evaluated: {s['evaluated_frames']} of {s['frames']} frames have a reference pose (3 are needed)")


def evaluated_on(metrics: dict) -> str:
    """'evaluated on N of M frames' (the frames that have a reference pose)."""
    return f"evaluated on {metrics['evaluated_frames']} of {metrics['frames']} frames"


def _run_refine_settings(run: Path):
    """A run's own refine settings (from its run.json)."""
    from rrto_slam.config import config_from_dict
    from rrto_slam.run_folder import RunFolder

    return config_from_dict(RunFolder(run).meta()["config"]).refine


def _cmd_compare(args: argparse.Namespace) -> int:
    from rrto_slam.compare import compare

    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not names:
        from rrto_slam.errors import InputError

        raise InputError("--variants needs at least one variant name")
    configs = {}
    for name in names:  # a row (and its run folder) is named by its variant preset's name, never by a file's path
        cfg = _track_config(args, name)
        if cfg.variant in configs:
            from rrto_slam.errors import InputError

            raise InputError(f"--variants: two rows are named {cfg.variant!r}")
        configs[cfg.variant] = cfg
    first = next(iter(configs.values()))
    src = _open_input(args, first.stride, first.max_frames, first.resolution)
    configs = {key: _track_config(args, name, src) for key, name in zip(list(configs), names)}
    log.info("input: %s", src.describe())
    if src.choices is not None:
        log.info("%s", src.choices.line())
    reference = None
    if args.gt is not None:
        from rrto_slam.report import load_reference

        reference = load_reference(args.gt, raw_depth=args.raw_depth)
    compare(src, configs, args.out, with_open3d=args.with_open3d, progress=not args.no_progress,
            reference=reference, overwrite=args.overwrite, with_colmap=args.with_colmap,
            colmap_width=args.colmap_width)
    print((args.out / "compare.md").read_text())
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rrto_slam.sweep import TABLE_MD, load_suite, sweep

    suite = load_suite(args.suite, args.sequence)
    table = sweep(suite, args.out, address=args.address, cpus_per_run=args.cpus_per_run, resume=args.resume,
                  max_retries=args.max_retries, progress=not args.no_progress)
    print((args.out / TABLE_MD).read_text())
    failed = [r for r in table["runs"] if r.get("status") != "complete"]
    return 1 if failed else 0


def _cmd_view(args: argparse.Namespace) -> int:
    from rrto_slam.viewer import view

    return view(args.run, host=args.host, port=args.port)


def _cmd_export(args: argparse.Namespace) -> int:
    from rrto_slam.export import export_run

    out = export_run(args.run, args.format, args.out, images=not args.no_images)
    print(f"wrote {args.format} export to {out}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from rrto_slam.report import evaluate, format_table

    metrics = evaluate(args.estimate, args.gt, args.align, args.delta, args.max_diff, raw_depth=args.raw_depth,
                       t_offset=args.t_offset)
    print(json.dumps(metrics) if args.json else format_table(metrics))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rrto-slam", description="COLMAP-free tracking and 3D Gaussian Splatting")
    ap.add_argument("--version", action="version", version=f"rrto-slam {__version__}")
    ap.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = ap.add_subparsers(dest="command", required=True)

    from rrto_slam.synthetic import MOTIONS, ROOMS, TEXTURES

    p = sub.add_parser("synth", help="render a synthetic textured-room sequence with exact ground truth")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--motion", choices=MOTIONS, default="smooth",
                   help="pauses: a still stretch and a turn on the spot (no parallax) in a smooth path; forward: the "
                   "camera looks where it goes; loop: a circle about the room's centre, looking outwards (a closed "
                   "loop every 209 frames)")
    p.add_argument("--room", choices=tuple(ROOMS), default="default",
                   help="large: a hall three times the size (distant walls, little parallax)")
    p.add_argument("--texture", choices=TEXTURES, default="rich",
                   help="weak: walls, floor and ceiling nearly flat; only the objects carry detail; mirrored: "
                   "the scene the same after a half turn (every view has a twin: a trap for loop closure)")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--speed", type=int, default=1, help="path frames covered per frame: faster motion, wider "
                   "baselines (e.g. for COLMAP)")
    p.add_argument("--distortion", default=None, help="render through a lens with this distortion "
                   "k1,k2,p1,p2[,k3] (OpenCV's order); the intrinsics files carry it")
    p.add_argument("--rolling-shutter", type=float, default=0.0, metavar="SECONDS", help="render through a "
                   "rolling shutter with this readout time: each row from the pose at its own time")
    p.add_argument("--fov", type=float, default=None, metavar="DEG", help="the camera's horizontal field of view "
                   "(default 60; square pixels, centred)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the timestamps and the video (default 30)")
    p.add_argument("--overwrite", action="store_true", help="replace a sequence synth wrote in --out (a folder "
                   "of other files is never touched)")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("info", help="describe what an input path holds (source kind, frames, intrinsics)")
    p.add_argument("input", type=Path)
    p.add_argument("--stride", type=_stride, default="auto", help="every N-th frame, or auto (default: what track "
                   "would choose)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--resolution", default="auto", help="WxH tracking resolution, native, or auto (default: "
                   "what track would choose)")
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy at the tracking resolution")
    p.add_argument("--distortion", default=None, help="lens distortion k1,k2,p1,p2[,k3] (OpenCV's order)")
    p.add_argument("--rolling-shutter", type=float, default=None, metavar="SECONDS", help=ROLLING_SHUTTER_HELP)
    p.add_argument("--raw-depth", action="store_true", help=RAW_DEPTH_HELP)
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("track", help="track a sequence into a trajectory and a Gaussian scene")
    p.add_argument("input", type=Path, nargs="?", help="video, image folder, TUM RGB-D, 7-Scenes or COLMAP folder")
    p.add_argument("--out", type=Path, help="run folder to write")
    p.add_argument("--resume", type=Path, metavar="RUN", help="continue the run in RUN from its checkpoint "
                   "(nothing else is given: RUN knows its input and settings)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="checkpoint every N tracked frames (default 10; 0: never)")
    p.add_argument("--variant", default=None, help="a row of docs/design.md section 2 (default rrto-graph): "
                   + ", ".join(VARIANTS))
    p.add_argument("--view", action="store_true", help="watch the run in the browser as it is tracked (as `view` "
                   "shows a run); the viewer stays up after the run until Ctrl-C")
    p.add_argument("--view-host", default="127.0.0.1", help="the viewer's address (with --view)")
    p.add_argument("--view-port", type=int, default=None, help="the viewer's port (default: the first free from 8080)")
    _add_track_options(p)
    p.set_defaults(func=_cmd_track)

    p = sub.add_parser("compare", help="run several variants on the same frames; table and figures")
    p.add_argument("input", type=Path, help="an input with reference poses (RGB-D dataset, synthetic, COLMAP)")
    p.add_argument("--variants", required=True, help="comma-separated, e.g. photometric,rrto,rrto-graph")
    p.add_argument("--out", required=True, type=Path, help="folder for compare.md / .json, figures, run folders")
    p.add_argument("--with-open3d", action="store_true", help="add Open3D's RGB-D odometry (hybrid) as a row")
    p.add_argument("--with-colmap", action="store_true", help="add COLMAP (pycolmap: SIFT, sequential matching, "
                   "incremental mapping) on the same frames as a row; the known intrinsics stay fixed")
    p.add_argument("--colmap-width", type=int, default=None, metavar="W",
                   help="width of the frames COLMAP sees (default: the input's native size)")
    p.add_argument("--gt", type=Path, default=None, help="reference poses (TUM file or dataset folder) for an input "
                   "without its own, e.g. a video of a dataset sequence; matched by timestamp")
    _add_track_options(p)
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("refine", help="train the run's Gaussians at native (or another) resolution on its tracked "
                       "frames with 3DGS's schedule; held-out views scored as --eval-views does")
    p.add_argument("run", type=Path, nargs="?", help="a finished run folder")
    p.add_argument("--out", type=Path, default=None, help="run folder to write (default RUN/refined)")
    p.add_argument("--resume", type=Path, metavar="RUN2", help="continue the refinement in RUN2 from its checkpoint")
    p.add_argument("--resolution", default=None, help="native (default) or WxH")
    p.add_argument("--iters", type=int, default=None, help="Adam iterations (default 3000)")
    p.add_argument("--poses", choices=("frozen", "joint"), default=None, help="joint: refine the training poses too")
    p.add_argument("--sh-degree", type=int, default=None, choices=range(4), help="spherical-harmonic degree (0-3, "
                   "default 0), raised one band every refine.sh_every iterations")
    p.add_argument("--poses-from", choices=("tracked", "reference"), default=None, help="reference: train from the "
                   "input's reference poses instead (to measure what pose error costs the scene)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N", help="checkpoint every N iterations "
                   "(default 500; 0: never)")
    p.add_argument("--set", action="append", metavar="refine.KEY=VALUE", help="override a refine setting "
                   "(repeatable)")
    p.add_argument("--overwrite", action="store_true", help="replace a refined run already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("view", help="a run in the browser: splats, cameras coloured by c_k, the reference, a time "
                       "slider (viser)")
    p.add_argument("run", type=Path, help="a run folder")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=None, help="default: the first free port from 8080")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser("sweep", help="every (sequence, variant, seed) of a suite file as a track run on Ray, "
                       "one table (see rrto_slam/sweep.py for the file)")
    p.add_argument("suite", type=Path, help="suite YAML: sequences, variants, optional config and seeds")
    p.add_argument("--out", required=True, type=Path, help="folder for the run folders, table.md / .json and "
                   "ablation.png")
    p.add_argument("--sequence", action="append", metavar="PATH", help="track these inputs instead of the suite's "
                   "sequences (repeatable)")
    p.add_argument("--address", default=None, help="join a running Ray cluster: auto or HOST:PORT (default: start "
                   "a local Ray instance on this machine's cores)")
    p.add_argument("--cpus-per-run", type=int, default=1, metavar="N", help="cores each run declares and its "
                   "kernels use (default 1)")
    p.add_argument("--resume", action="store_true", help="continue a sweep in --out: complete runs of the same "
                   "settings are kept, unfinished ones continue from their checkpoints")
    p.add_argument("--max-retries", type=int, default=3, help="times a run is retried when its worker dies")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("eval", help="trajectory metrics (evo conventions) of a run or a TUM file against a reference")
    p.add_argument("estimate", type=Path, help="run folder or TUM trajectory file")
    p.add_argument("--gt", type=Path, default=None, help="TUM file or dataset folder with poses (default: the "
                   "run's own source)")
    p.add_argument("--align", choices=("se3", "sim3", "none"), default="sim3")
    p.add_argument("--delta", type=int, default=1, help="RPE frame distance")
    p.add_argument("--max-diff", type=float, default=0.01, help="timestamp association tolerance (s)")
    p.add_argument("--t-offset", type=float, default=0.0, metavar="S", help="seconds added to the estimate's "
                   "timestamps before association with --gt (a camera clock offset against the reference's)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.add_argument("--raw-depth", action="store_true", help="with --gt a 7-Scenes folder: score against the depth "
                   "camera's poses (for a run tracked with --raw-depth; a run folder's own source knows)")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("export", help="export a run as tum, colmap, nerfstudio or ply")
    p.add_argument("run", type=Path)
    p.add_argument("--format", required=True, choices=("tum", "colmap", "nerfstudio", "ply"))
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--no-images", action="store_true", help="colmap / nerfstudio: do not write the frames")
    p.set_defaults(func=_cmd_export)
    return ap


def _add_track_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="preset name in configs/ or a YAML file (default: default)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. "
                   "tracking.lambda_depth=0 (repeatable)")
    p.add_argument("--stride", type=_stride, default=None, help="track every N-th frame (default auto: a "
                   "video's frame rate decides, about 6 tracked frames a second; images: every one)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--keyframe-every", type=int, default=None, metavar="N",
                   help="every N-th tracked frame is a keyframe, tracked by every stage of the variant; the frames "
                   "between are tracked against the last keyframe alone (default 1: every frame; 5 suits 30 fps "
                   "input at --stride 1)")
    p.add_argument("--resolution", default=None, help="tracking resolution WxH (e.g. 160x120), native, or auto "
                   "(default: 160 px across where the input is wider)")
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy at the tracking resolution")
    p.add_argument("--intrinsics-file", default=None, type=Path, help="3x3 K or 'fx fy cx cy' (native size), "
                   "optionally a last line of distortion coefficients k1 k2 p1 p2 [k3]")
    p.add_argument("--distortion", default=None, help="lens distortion k1,k2,p1,p2[,k3] (OpenCV's order) of the "
                   "camera: each frame is undistorted once; 0,0,0,0 turns a calibration's own off")
    p.add_argument("--rolling-shutter", type=float, default=None, metavar="SECONDS", help=ROLLING_SHUTTER_HELP)
    p.add_argument("--depth", default=None, help="depth source: sensor (default for RGB-D inputs)")
    p.add_argument("--raw-depth", action="store_true", help=RAW_DEPTH_HELP)
    p.add_argument("--device", default=None, help="cpu or cuda")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--eval-views", action="store_true", help="hold out every 8th frame (4, 12, ...) and score "
                   "novel views (PSNR, SSIM, LPIPS) after tracking")
    p.add_argument("--refine-iters", type=int, default=None, metavar="N", help="after tracking, `refine` the run "
                   "for N iterations into RUN/refined (settings: --set refine.KEY=VALUE)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in the output folder (kept "
                   "until the new run has tracked frames)")


def _terminate(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _terminate) if threading.current_thread() is threading.main_thread() \
        else None
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO,
                        format="rrto-slam: %(levelname)s: %(message)s")
    try:
        return args.func(args)
    except RrtoError as exc:
        if args.debug:
            raise
        print(f"rrto-slam: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print(f"rrto-slam: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    raise SystemExit(main())
