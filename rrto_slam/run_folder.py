"""The run folder: what ``track`` writes, and the one place that creates, locks, reads and replaces it.

``RUN/`` holds ``run.json`` (status, settings, figures), ``trajectory.txt``, ``gaussians.ply``, ``frames.csv``,
``checkpoint.pt`` while a run goes, ``novel_views/`` with ``--eval-views``, and ``.lock``. Rules:

- A run holds an exclusive lock on ``RUN/.lock`` (``fcntl.flock``) from before it writes anything until it has
  written its last file. The operating system releases it when the process ends, however it ends (SIGKILL
  included), so a killed run never leaves a stale lock; a second ``track`` into the folder, or a ``--resume`` of a
  run that is still going, is refused with the holder's process id.
- A new run starts only in a folder that does not exist, is empty, or holds a run of this tool. A finished (or
  failed, interrupted, killed) run is replaced only with ``overwrite``; its files are then set aside in
  ``RUN/.previous/`` and put back if the new run ends before it has tracked two frames, so a failed start leaves
  the previous run as it was. Once the new run has written its outputs, ``.previous/`` is removed.
- Every file is written atomically (:func:`rrto_slam.file_interface.atomic_write`).
"""

from __future__ import annotations

import csv
import errno
import fcntl
import json
import logging
import os
import shutil
import stat
from pathlib import Path

import numpy as np

from rrto_slam.errors import DiskFullError, InputError
from rrto_slam.file_interface import format_timestamp, write_gaussian_ply, write_text_atomic, write_tum_trajectory
from rrto_slam.records import FRAME_COLUMNS

log = logging.getLogger(__name__)

RUN_JSON = "run.json"
TRAJECTORY = "trajectory.txt"
GAUSSIANS = "gaussians.ply"
FRAMES_CSV = "frames.csv"
CHECKPOINT = "checkpoint.pt"
NOVEL_VIEWS = "novel_views"
LOCK = ".lock"
PREVIOUS = ".previous"
OUTPUTS = (RUN_JSON, TRAJECTORY, GAUSSIANS, FRAMES_CSV, CHECKPOINT, NOVEL_VIEWS)
_BOOKKEEPING = (LOCK, PREVIOUS)


def source_spec(source) -> dict:
    """What :func:`reopen_source` needs to open ``source`` again with the same frames."""
    i = source.intrinsics
    spec = {"kind": source.kind, "path": str(Path(source.path).resolve()), "stride": source.stride,
            "max_frames": source.max_frames, "resolution": list(source.resolution),
            "intrinsics": [i.fx, i.fy, i.cx, i.cy], "frames": len(source), "options": source.options()}
    if source.distortion:  # the camera the frames came from; "intrinsics" is the pinhole they were undistorted to
        c = source.input_intrinsics
        spec["distorted_camera"] = {"intrinsics": [c.fx, c.fy, c.cx, c.cy], "size": [c.width, c.height],
                                    "distortion": list(source.distortion)}
    if source.readout:  # reopened with the same rolling-shutter readout: the same frames
        spec["rolling_shutter"] = source.readout
    if source.intrinsics_guessed:  # "intrinsics" is a guess or an estimate: the bundle adjustment refines it
        spec["intrinsics_guessed"] = True
    if source.camera_note:  # where an uncalibrated camera's intrinsics came from
        spec["camera"] = dict(source.camera_note)
    if source.choices is not None:  # what `track` chose where no option said (choices.py)
        spec["choices"] = source.choices.summary()
    return spec


SOURCE_OPTIONS = {"raw_depth": bool}  # what :meth:`FrameSource.options` may give back, with its type
STATUSES = ("running", "complete", "failed", "interrupted")


def check_source_spec(spec, where: str) -> dict:
    """``spec`` (run.json's ``source``) as :func:`source_spec` writes it, else :class:`InputError` naming the first
    key that is not: a run.json edited by hand is refused in one line before anything reads it."""
    def bad(key: str, want: str, got) -> InputError:
        return InputError(f"{where}: 'source.{key}' must be {want}, got {json.dumps(got)[:60]}; the run folder was "
                          "edited: track the input again")

    def number_list(key: str, value, sizes: tuple[int, ...], want: str, positive: bool = False) -> None:
        if not (isinstance(value, list) and len(value) in sizes and all(_is_number(v) for v in value)
                and all(v > 0 for v in value if positive)):
            raise bad(key, want, value)

    if not isinstance(spec, dict):
        raise InputError(f"{where}: no 'source' (the input the run tracked); the run folder was edited or is not "
                         "an rrto-slam run: track the input again")
    for key in ("kind", "path"):
        if not isinstance(spec.get(key), str) or not spec.get(key):
            raise bad(key, "a string", spec.get(key))
    res = spec.get("resolution")
    if not (isinstance(res, list) and len(res) == 2 and all(_is_int(v) and v > 0 for v in res)):
        raise bad("resolution", "[width, height]", res)
    number_list("intrinsics", spec.get("intrinsics"), (4,), "[fx, fy, cx, cy]")
    if not (_is_int(spec.get("stride", 1)) and spec.get("stride", 1) >= 1):
        raise bad("stride", "a whole number >= 1", spec.get("stride"))
    for key in ("max_frames", "frames"):
        if spec.get(key) is not None and not (_is_int(spec[key]) and spec[key] >= 1):
            raise bad(key, "a whole number >= 1", spec[key])
    options = spec.get("options", {})
    if not isinstance(options, dict):
        raise bad("options", "a mapping", options)
    for key, value in options.items():
        if key not in SOURCE_OPTIONS or not isinstance(value, SOURCE_OPTIONS[key]):
            raise bad(f"options.{key}", f"one of {', '.join(SOURCE_OPTIONS)} with a value of its type", value)
    cam = spec.get("distorted_camera")
    if cam is not None:
        if not isinstance(cam, dict):
            raise bad("distorted_camera", "a mapping", cam)
        number_list("distorted_camera.intrinsics", cam.get("intrinsics"), (4,), "[fx, fy, cx, cy]")
        number_list("distorted_camera.size", cam.get("size"), (2,), "[width, height]", positive=True)
        number_list("distorted_camera.distortion", cam.get("distortion"), (4, 5, 8), "4, 5 or 8 numbers")
    if spec.get("rolling_shutter") is not None and not _is_number(spec["rolling_shutter"]):
        raise bad("rolling_shutter", "a number of seconds", spec["rolling_shutter"])
    return spec


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def reopen_source(spec: dict, where: str = "run.json"):
    """The source ``spec`` describes, with its stride, frame cap, resolution and intrinsics; refused when the input
    no longer has the number of frames it had."""
    from rrto_slam.camera import Intrinsics
    from rrto_slam.data import open_source

    check_source_spec(spec, where)
    w, h = spec["resolution"]
    if "distorted_camera" in spec:
        cam = spec["distorted_camera"]
        intrinsics, distortion = Intrinsics(*cam["intrinsics"], *cam["size"]), cam["distortion"]
    else:
        intrinsics, distortion = Intrinsics(*spec["intrinsics"], w, h), ()
    src = open_source(spec["path"], stride=spec.get("stride", 1), max_frames=spec.get("max_frames"),
                      resolution=(w, h), intrinsics=intrinsics, distortion=distortion,
                      rolling_shutter=spec.get("rolling_shutter"), **spec.get("options", {}))
    if "frames" in spec and len(src) != spec["frames"]:
        raise InputError(f"{spec['path']}: the input now has {len(src)} frames, the run tracked from "
                         f"{spec['frames']}; it changed since")
    src.intrinsics_guessed = bool(spec.get("intrinsics_guessed", False))  # given back, it was still a guess
    src.camera_note = spec.get("camera") if isinstance(spec.get("camera"), dict) else None
    picked = spec.get("choices")
    if isinstance(picked, dict):
        from rrto_slam.choices import InputChoices

        src.choices = InputChoices(src.stride, tuple(src.resolution), [str(r) for r in picked.get("reasons", [])])
    else:
        src.choices = None
    return src


class RunFolder:
    """``RunFolder(path)``: read a run (:meth:`meta`, :meth:`trajectory`, :meth:`reopen_source`), or claim the
    folder for writing (:meth:`claim_new`, :meth:`claim_existing`) and :meth:`release` it at the end."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_fd: int | None = None

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    def file(self, name: str) -> Path:
        return self.path / name

    # -- reading ----------------------------------------------------------------------------------------------
    def read_meta(self) -> dict | None:
        """``run.json`` as a dict, or None where there is none (or it is not this tool's)."""
        try:
            meta = json.loads(self.file(RUN_JSON).read_text())
        except (OSError, ValueError):
            return None
        return meta if isinstance(meta, dict) and "status" in meta else None

    def is_run(self) -> bool:
        return self.read_meta() is not None

    def holder(self) -> int | None:
        """The process id of the run holding the folder's lock (0 when it is held but the id is unknown), or None."""
        path = self.file(LOCK)
        if self._lock_fd is not None:
            return os.getpid()
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                return int(os.read(fd, 32).decode().strip() or 0)
            except ValueError:
                return 0
        finally:
            os.close(fd)
        return None

    def meta(self, finished: bool = True) -> dict:
        """``run.json`` of a run; with ``finished``, refused while the run is going or after it was killed."""
        if not self.path.is_dir():
            raise InputError(f"{self.path}: no such run folder")
        meta = self.read_meta()
        if meta is None:
            raise InputError(f"{self.path}: not a run folder (no {RUN_JSON})")
        if meta["status"] not in STATUSES:
            raise InputError(f"{self.file(RUN_JSON)}: 'status' must be one of {', '.join(STATUSES)}, got "
                             f"{json.dumps(meta['status'])[:60]}; the run folder was edited")
        if "source" in meta or "config" in meta:  # a run's own run.json (a refined run's has the same keys)
            check_source_spec(meta.get("source"), str(self.file(RUN_JSON)))
            if not isinstance(meta.get("config"), dict):
                raise InputError(f"{self.file(RUN_JSON)}: 'config' must be a mapping of settings; the run folder "
                                 "was edited")
        if finished and meta["status"] == "running":
            pid = self.holder()
            if pid is not None:
                raise InputError(f"{self.path}: the run is still going (process {pid or 'unknown'}); "
                                 "try again once it has finished")
            raise InputError(f"{self.path}: the run did not finish (run.json says running and no process holds it: "
                             f"it was killed); {self._way_on()}")
        return meta

    def _way_on(self) -> str:
        """What a user can do with a killed run: resume it from its checkpoint, or track it again."""
        if self.file(CHECKPOINT).is_file():
            return f"continue it with `rrto-slam track --resume {self.path}`"
        return f"it was {self._killed_early()}"

    def _killed_early(self) -> str:
        return (f"killed before its first checkpoint, so it cannot be resumed: track the input again with "
                f"`--out {self.path} --overwrite`")

    def why_no_checkpoint(self) -> str:
        """Why a run has no checkpoint to resume from, as a clause for an error message (asked under the run's
        lock, so a run.json that says running is one of a run that was killed)."""
        meta = self.read_meta()
        if meta is None:
            return " (not an rrto-slam run folder)"
        if meta["status"] == "running":
            return f" (it was {self._killed_early()})"
        if meta["status"] == "complete":
            return " (the run is complete)"
        return f" (run.json says the run is {meta['status']}; track the input again with `--overwrite`)"

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``(timestamps, camera-to-world poses)`` of a finished run; a failed run's frames so far, with a warning."""
        from rrto_slam.file_interface import read_tum_trajectory

        meta = self.meta()
        if not self.file(TRAJECTORY).is_file():
            raise InputError(f"{self.path}: the run has no {TRAJECTORY} (status {meta['status']})")
        if meta["status"] != "complete":
            log.warning("%s: the run is %s and holds %s of %s frames", self.path, meta["status"],
                        meta.get("frames_tracked", "?"), meta.get("frames_total", "?"))
        return read_tum_trajectory(self.file(TRAJECTORY))

    def reopen_source(self):
        """The run's input, opened as the run read it (stride, frame cap, resolution, intrinsics)."""
        return reopen_source(self.meta(finished=False)["source"], str(self.file(RUN_JSON)))

    def tracked_indices(self) -> list[int]:
        """The source's own frame number of each tracked frame, in order (held-out views are not among them);
        :class:`InputError` naming the line where frames.csv is not what the run wrote."""
        path = self.file(FRAMES_CSV)
        try:
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as exc:
            raise InputError(f"{path}: cannot read the run's frame list ({exc.strerror})") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: not a frame list ({exc})") from None
        out = []
        for line, row in enumerate(rows, start=2):
            text = row.get("index")
            if text is None or not text.strip().isdigit():
                raise InputError(f"{path}:{line}: 'index' must be a frame number, got {text!r}; the run folder was "
                                 "edited")
            out.append(int(text))
        if len(set(out)) != len(out):
            raise InputError(f"{path}: a frame is listed twice; the run folder was edited")
        return out

    def checked_indices(self, source, n_poses: int) -> list[int]:
        """:meth:`tracked_indices`, checked against the run's source and its trajectory: one row a pose, each a
        frame the source has."""
        indices = self.tracked_indices()
        if len(indices) != n_poses:
            raise InputError(f"{self.file(FRAMES_CSV)}: lists {len(indices)} frames, {TRAJECTORY} holds {n_poses} "
                             "poses; the run folder was edited")
        have = {source.source_index(k) for k in range(len(source))}
        for line, index in enumerate(indices, start=2):
            if index not in have:
                raise InputError(f"{self.file(FRAMES_CSV)}:{line}: frame {index} is not a frame of the run's input "
                                 f"({len(source)} frames); the run folder was edited")
        return indices

    def held_out_positions(self) -> list[int]:
        """Source positions (after stride) held out for novel-view scoring, not tracked."""
        return list(self.meta(finished=False).get("held_out_positions", []))

    # -- writing ----------------------------------------------------------------------------------------------
    def check_new(self, overwrite: bool = False) -> None:
        """Raise :class:`InputError` where a new run may not start here; touches nothing."""
        p = self.path
        if p.exists() and not p.is_dir():
            raise InputError(f"{p}: --out must be a folder, this is a file")
        if not p.exists() or not self._contents():
            return
        meta = self.read_meta()
        if meta is None:
            raise InputError(f"{p}: the folder holds files but is not an rrto-slam run folder (no {RUN_JSON}); "
                             "give --out a new or empty folder")
        pid = self.holder() if self._lock_fd is None else None  # under our own lock, nobody else holds it
        if pid is not None:
            raise InputError(f"{p} is in use by process {pid or 'unknown'}")
        if not overwrite:
            status = meta["status"] if meta["status"] != "running" else "killed"
            resume = (f", or continue it with --resume {p}" if status != "complete" and self.file(CHECKPOINT).is_file()
                      else "")
            raise InputError(f"{p}: holds a {status} run ({meta.get('frames_tracked', 0)} frames tracked); pass "
                             f"--overwrite to replace it{resume}")

    def claim_new(self, overwrite: bool = False) -> RunFolder:
        """Lock the folder for a new run, setting a previous run's files aside (see the module's rules)."""
        self.check_new(overwrite)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write the run folder ({exc.strerror})") from None
        self._lock()
        try:
            self.check_new(overwrite)  # again under the lock: another run may have started in between
            if self._contents():
                self._set_aside()
        except BaseException:
            self.release()
            raise
        return self

    def claim_existing(self) -> RunFolder:
        """Lock the folder of a run to continue it (``--resume``)."""
        if not self.path.is_dir():
            raise InputError(f"{self.path}: no such run folder")
        if not self.is_run():  # checked before the lock, which would leave a file in somebody's folder
            raise InputError(f"{self.path}: not an rrto-slam run folder (no {RUN_JSON}); nothing to resume")
        self._lock()
        self._drop_links(NOVEL_VIEWS, PREVIOUS)
        return self

    def finish(self, frames_tracked: int, complete: bool) -> None:
        """After the last write: a run that tracked at least two frames (or completed) replaces the previous one for
        good; one that did not is removed and the previous run put back. Then the lock is released."""
        try:
            previous = self.file(PREVIOUS)
            if previous.is_dir():
                if complete or frames_tracked >= 2:
                    shutil.rmtree(previous, ignore_errors=True)
                else:
                    self._restore(previous)
        finally:
            self.release()

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the lock
            self._lock_fd = None

    # -- helpers ----------------------------------------------------------------------------------------------
    def _contents(self) -> list[Path]:
        return [q for q in self.path.iterdir() if q.name not in _BOOKKEEPING]

    def _drop_links(self, *names: str) -> None:
        """Remove links standing at the names of folders this tool creates and writes into (under the lock): a
        link planted there is removed, never written through, as the rename of a file replaces one."""
        for name in names:
            if self.file(name).is_symlink():
                log.warning("%s: a link where rrto-slam keeps its own folder; removed", self.file(name))
                self.file(name).unlink()

    def _lock(self) -> None:
        path = self.file(LOCK)
        try:  # a link planted as .lock is not followed, so no other file is truncated
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise InputError(f"{path} is a symbolic link; rrto-slam creates that file itself: remove the "
                                 "link") from None
            raise InputError(f"{self.path}: cannot write the run folder ({exc.strerror})") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:  # a second name would let the PID overwrite a file
            os.close(fd)
            raise InputError(f"{path} is not a plain file of its own (a hard link or a special file); rrto-slam "
                             "creates that file itself: remove it")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"{self.path} is in use by process {self.holder() or 'unknown'}") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def _set_aside(self) -> None:
        previous = self.file(PREVIOUS)
        self._drop_links(PREVIOUS)
        shutil.rmtree(previous, ignore_errors=True)
        previous.mkdir()
        for q in self._contents():
            os.replace(q, previous / q.name)
        log.info("%s: replacing the run it held (kept in %s until this run has tracked frames)", self.path,
                 PREVIOUS)

    def _restore(self, previous: Path) -> None:
        for q in self._contents():
            shutil.rmtree(q) if q.is_dir() else q.unlink()
        for q in previous.iterdir():
            os.replace(q, self.path / q.name)
        previous.rmdir()
        log.warning("%s: the new run ended before it had tracked two frames; the previous run is kept", self.path)


# -- the files a run writes ---------------------------------------------------------------------------------------
def write_running(folder: RunFolder, source, cfg) -> None:
    """Mark the folder as a run in progress (run.json: ``running``, the source and the settings)."""
    doc = {"status": "running", "variant": cfg.variant, "source": source_spec(source), "config": cfg.to_dict(),
           "config_hash": cfg.fingerprint()}
    write_text_atomic(folder.file(RUN_JSON), json.dumps(doc, indent=2) + "\n")


def write_outputs(folder: RunFolder, source, cfg, result, gmap) -> DiskFullError | None:
    """Write the run's files (``result``: a :class:`~rrto_slam.records.RunResult`; ``gmap``: the global map or
    None). A full disk stops the outputs but not run.json (status ``failed``, if it still fits); the checkpoint goes
    only once everything is written. Returns the disk-full error, if one happened."""
    try:
        write_run(folder, source, cfg, result, gmap)
    except DiskFullError as exc:
        result.summary.update(status="failed", error=str(exc))
        try:
            write_text_atomic(folder.file(RUN_JSON), json.dumps(_run_doc(source, cfg, result), indent=2) + "\n")
        except DiskFullError:
            pass
        return exc
    if result.summary["status"] == "complete":
        folder.file(CHECKPOINT).unlink(missing_ok=True)
    return None


def write_run(folder: RunFolder, source, cfg, result, gmap) -> None:
    """trajectory.txt, gaussians.ply, frames.csv and run.json of a run."""
    from rrto_slam.devices import to_host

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


def _run_doc(source, cfg, result) -> dict:
    return {**result.summary, "source": source_spec(source), "config": cfg.to_dict(),
            "config_hash": cfg.fingerprint(), "versions": package_versions()}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_frames_csv(path: Path) -> list[dict]:
    """frames.csv's rows as dicts of strings, by column name."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def package_versions() -> dict:
    """The versions run.json records: this package, Python and the libraries the numbers depend on."""
    import platform
    from importlib.metadata import version

    import cv2
    import numba
    import torch

    from rrto_slam import __version__

    versions = {"rrto_slam": __version__, "python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "numba": numba.__version__, "opencv": cv2.__version__}
    try:
        versions["gtsam"] = version("gtsam")
    except Exception:  # noqa: BLE001 - the version string is informational only
        pass
    return versions
