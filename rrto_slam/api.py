"""The library's API: open an input, build a config, track. The command line (:mod:`rrto_slam.cli`) and the sweep
(:mod:`rrto_slam.sweep`) are thin shells over it; a notebook uses it directly::

    from rrto_slam import track
    result = track("video.mp4", "runs/video", resolution="160x120", stride=5)
    result.poses_c2w  # (N, 4, 4) camera-to-world, one per tracked frame; result.summary is run.json's figures

Every keyword a function here takes has the name of the ``rrto-slam track`` option it stands for
(:data:`INPUT_OPTIONS`, :data:`SETTING_OPTIONS`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from rrto_slam.errors import InputError

log = logging.getLogger("rrto_slam")

# how the input is read (opened once, before the config applies)
INPUT_OPTIONS = ("intrinsics", "intrinsics_file", "distortion", "rolling_shutter", "raw_depth")
# what a run tracks with: config keys the command line names directly (the rest through ``set``)
SETTING_OPTIONS = ("stride", "max_frames", "resolution", "depth", "device", "seed", "eval_views", "checkpoint_every",
                   "keyframe_every", "refine_iters")
TRACK_OPTIONS = ("config", "set", *INPUT_OPTIONS, *SETTING_OPTIONS)  # "set": the overrides
"""The options of one track run, beyond its input, output and variant (a sweep's sequences take these)."""
_CONFIG_KEYS = {"refine_iters": "refine.iters"}  # an option whose config key is not its own name


def make_config(config: str | None = None, overrides: list[str] | tuple[str, ...] = (), variant: str | None = None,
                **settings):
    """The :class:`~rrto_slam.config.Config` of a run: the preset or YAML file ``config`` (default: ``default``),
    then ``overrides`` (``KEY=VALUE``), then the ``settings`` (:data:`SETTING_OPTIONS`; None leaves a key alone),
    and ``variant``; checked, and its device checked for availability."""
    from rrto_slam.config import load_config
    from rrto_slam.devices import check_device

    unknown = set(settings) - set(SETTING_OPTIONS)
    if unknown:
        raise InputError(f"unknown setting {sorted(unknown)[0]!r} (settings: {', '.join(SETTING_OPTIONS)})")
    items = list(overrides)
    for key in SETTING_OPTIONS:
        value = settings.get(key)
        if key == "eval_views" and not value:
            continue
        if value is not None:
            items.append(f"{_CONFIG_KEYS.get(key, key)}={value}")
    cfg = load_config(config or "default", items, variant=variant)
    check_device(cfg.device)
    return cfg


MONOCULAR_PRESET = "monocular"  # configs/monocular.yaml: a monocular input's preset where none is given


def config_for(source, config: str | None = None, overrides: list[str] | tuple[str, ...] = (),
               variant: str | None = None, **settings):
    """:func:`make_config` for a run on ``source``: where no ``config`` is given and the run is monocular (no depth
    sensor in the input, or ``depth`` other than sensor) and ends with the bundle adjustment (``bundle.enabled``,
    as the default variant has it), the ``monocular`` preset in place of ``default``; the choice is added to
    ``source.choices``."""
    from rrto_slam.choices import InputChoices
    from rrto_slam.pipeline import depth_mode

    cfg = make_config(config, overrides, variant, **settings)
    if config is not None or depth_mode(source, cfg) == "sensor" or not cfg.bundle.enabled:
        return cfg  # without the bundle adjustment (the paper's variants) the tracker's iterations are the result
    reason = f"no depth sensor: the {MONOCULAR_PRESET} preset (the tracker at the fast preset's iterations)"
    if source.choices is None:
        source.choices = InputChoices(source.stride, tuple(source.resolution), [])
    if reason not in source.choices.reasons:  # one line for all of compare's rows
        source.choices.reasons.append(reason)
    return make_config(MONOCULAR_PRESET, overrides, variant, **settings)


def open_input(path: str | Path, stride: int | str = 1, max_frames: int | None = None,
               resolution: str | None = None, *, intrinsics: str | None = None,
               intrinsics_file: str | Path | None = None, distortion: str | None = None,
               rolling_shutter: float | None = None, raw_depth: bool = False):
    """The :class:`~rrto_slam.data.FrameSource` for ``path`` with the given stride, frame cap, resolution (``WxH``)
    and camera: ``intrinsics`` (``fx,fy,cx,cy`` at the tracking resolution) or ``intrinsics_file`` (at native
    size), ``distortion`` (``k1,k2,p1,p2[,k3]``), a rolling-shutter readout in seconds, 7-Scenes' ``raw_depth``.
    ``stride`` and ``resolution`` may be ``auto``: chosen from the input (:mod:`rrto_slam.choices`); the source's
    ``choices`` then says what was chosen and why (``None`` where nothing was left to choose)."""
    from rrto_slam.choices import AUTO, choose
    from rrto_slam.data import open_source

    options = dict(intrinsics=intrinsics, intrinsics_file=intrinsics_file, distortion=distortion,
                   rolling_shutter=rolling_shutter, raw_depth=raw_depth)
    picked = None
    if AUTO in (stride, resolution):
        with _no_guess_warning():  # the input's size and rate first; the source itself is opened below
            probe = open_source(path, raw_depth=True) if raw_depth else open_source(path)
        native = probe.native_intrinsics
        picked = choose((native.width, native.height), getattr(probe, "fps", None), probe.kind == "video", stride,
                        resolution, len(probe))
        stride, resolution = picked.stride, "{}x{}".format(*picked.resolution)
    with _no_guess_warning():  # a field-of-view guess is the last resort: the camera is estimated first
        src = _open(path, stride, max_frames, resolution, **options)
    if src.intrinsics_guessed:
        src = _self_calibrated(src, path, stride, max_frames, resolution, options)
    src.choices = picked
    return src


def _self_calibrated(src, path, stride, max_frames, resolution, options):
    """``src`` with the focal length :func:`~rrto_slam.self_calibration.estimate_focal` finds in its first frames
    (still marked ``intrinsics_guessed``: not a calibration, so the bundle adjustment refines it), or as it is, with
    the field-of-view guess's warning, where the frames do not give one."""
    from rrto_slam.data.sources import DEFAULT_FOV_DEG
    from rrto_slam.self_calibration import CALIBRATION_FRAMES, CALIBRATION_WIDTH, estimate_focal

    src.check_frames()  # a frame that does not decode is named as `track` names it, before any is read here
    small = src.at_width(min(CALIBRATION_WIDTH, src.native_intrinsics.width))
    est = estimate_focal([small[k].rgb for k in range(min(len(small), CALIBRATION_FRAMES))])
    if est is None:
        log.warning("%s: no intrinsics given or found, and the first frames do not give a focal length; guessing a "
                    "%.0f degree horizontal field of view (pass --intrinsics fx,fy,cx,cy or --intrinsics-file for a "
                    "calibrated camera)", path, DEFAULT_FOV_DEG)
        src.camera_note = {"from": "guess", "fov_deg": DEFAULT_FOV_DEG}
        return src
    w, h = src.resolution
    cam = est.camera(w, h)
    log.warning("%s: no intrinsics given or found; the focal length estimated from the first frames: %.1f px at "
                "%dx%d (a %.1f degree field of view, +- %.1f px), refined by the bundle adjustment (pass --intrinsics "
                "or --intrinsics-file for a calibrated camera)", path, cam.fx, w, h, est.fov_deg,
                est.spread * w / est.width)
    calibrated = _open(path, stride, max_frames, resolution,
                       **{**options, "intrinsics": f"{cam.fx},{cam.fy},{cam.cx},{cam.cy}"})
    calibrated.intrinsics_guessed = True  # an estimate, not a calibration
    calibrated.camera_note = {"from": "self-calibration", **est.summary()}
    return calibrated


def _open(path, stride: int, max_frames: int | None, resolution: str | None, *, intrinsics=None,
          intrinsics_file=None, distortion=None, rolling_shutter=None, raw_depth=False):
    from rrto_slam.camera import Intrinsics, parse_distortion, read_calibration
    from rrto_slam.data import open_source, parse_resolution

    res = parse_resolution(resolution) if resolution not in (None, "native") else None
    extra: dict = {"raw_depth": True} if raw_depth else {}
    if distortion is not None:
        extra["distortion"] = parse_distortion(distortion) or ()
    if rolling_shutter:
        extra["rolling_shutter"] = rolling_shutter
    if intrinsics and intrinsics_file:
        raise InputError("give either --intrinsics or --intrinsics-file, not both")
    if not (intrinsics or intrinsics_file):
        return open_source(path, stride=stride, max_frames=max_frames, resolution=res, **extra)
    if intrinsics and res is not None:  # given at the tracking resolution, which is known: open once
        intr = Intrinsics.parse(intrinsics, *res)
        return open_source(path, stride=stride, max_frames=max_frames, resolution=res, intrinsics=intr, **extra)
    with _no_guess_warning():  # the size is needed first; the field-of-view guess this open makes is discarded
        w, h = open_source(path, stride=stride, max_frames=max_frames, resolution=res, **extra).resolution
    if intrinsics:
        intr = Intrinsics.parse(intrinsics, w, h)
    else:
        intr, file_dist = read_calibration(intrinsics_file, w, h)
        extra.setdefault("distortion", file_dist or ())
    return open_source(path, stride=stride, max_frames=max_frames, resolution=res, intrinsics=intr, **extra)


class _no_guess_warning:
    def __enter__(self):
        self.logger = logging.getLogger("rrto_slam.data.sources")
        self.level = self.logger.level
        self.logger.setLevel(logging.ERROR)

    def __exit__(self, *exc):
        self.logger.setLevel(self.level)


def open_for(path: str | Path, cfg, **input_options):
    """:func:`open_input` with the stride, frame cap and resolution of ``cfg``."""
    return open_input(path, cfg.stride, cfg.max_frames, cfg.resolution, **input_options)


def track(path: str | Path, out: str | Path, *, config: str | None = None,
          overrides: list[str] | tuple[str, ...] = (), variant: str | None = None, progress: bool = True,
          overwrite: bool = False, on_frame=None, **options):
    """Track the input at ``path`` into the run folder ``out`` and return the
    :class:`~rrto_slam.pipeline.RunResult` (trajectory, per-frame rows, run.json's summary). ``overrides``: what
    ``--set`` takes (``KEY=VALUE``); ``options``: the other options of ``rrto-slam track`` (:data:`INPUT_OPTIONS`,
    :data:`SETTING_OPTIONS`), by their underscored names."""
    from rrto_slam.pipeline import track_sequence

    unknown = set(options) - set(INPUT_OPTIONS) - set(SETTING_OPTIONS)
    if unknown:
        raise InputError(f"unknown track option {sorted(unknown)[0]!r} (options: {', '.join(TRACK_OPTIONS)})")
    settings = {k: v for k, v in options.items() if k in SETTING_OPTIONS}
    cfg = make_config(config, overrides, variant, **settings)
    src = open_for(path, cfg, **{k: v for k, v in options.items() if k in INPUT_OPTIONS})
    cfg = config_for(src, config, overrides, variant, **settings)
    log.info("input: %s", src.describe())
    if src.choices is not None:
        log.info("%s", src.choices.line())
    return track_sequence(src, cfg, Path(out), progress=progress, overwrite=overwrite, on_frame=on_frame)


def resume(run: str | Path, progress: bool = True, on_frame=None):
    """Continue the run in ``run`` from its checkpoint (:func:`rrto_slam.pipeline.resume_run`)."""
    from rrto_slam.pipeline import resume_run

    return resume_run(Path(run), progress=progress, on_frame=on_frame)
