"""Checkpoints of a running track, and resuming from them.

A checkpoint (``RUN/checkpoint.pt``) holds the tracker's state (:meth:`rrto_slam.pipeline.Tracker.state`): one
record per committed frame (poses, transitions and confidences, images, the recent frames' depth), the latest local
model, the global model with its Adam state and random generators, the smoother (as the calls that built it,
replayed on load), the monocular depth source, the config, and the process-wide torch / NumPy random states, plus
where in the source the loop stands and how to reopen the source. Its format number is checked on load: a
checkpoint of another layout is refused with one line, never half-read. It is written to a temporary file and
renamed over the previous one, so a run killed at any moment (SIGKILL included) leaves either the old or the new
checkpoint, never a torn one. Tracking is deterministic on the CPU, so a resumed run ends with the same trajectory
as an uninterrupted one.

A checkpoint holds plain data only (:mod:`rrto_slam.state`): it is read with ``torch.load(weights_only=True)``, so
a checkpoint planted in a run folder someone hands you cannot run code when the run is resumed; one that is not
this version's is refused in one line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import __version__, config
from rrto_slam.backend.factor_graph import NoiseConfig, PoseSmoother
from rrto_slam.backend.landmarks import LandmarkFront
from rrto_slam.backend.loops import LoopCloser
from rrto_slam.camera import Intrinsics
from rrto_slam.depth.monocular import GeometricDepthSource, NetworkDepthSource
from rrto_slam.depth.network import NetworkDepth
from rrto_slam.errors import InputError
from rrto_slam.mapping.global_map import DensifyStrategy, GlobalMap, MapAdam
from rrto_slam.records import FrameRecord
from rrto_slam.render.gaussians import GaussianCloud
from rrto_slam.run_folder import CHECKPOINT, RunFolder, source_spec
from rrto_slam.state import class_table, decode, encode, load_state, save_state
from rrto_slam.tracking.local_model import LocalModel
from rrto_slam.variants import StagesConfig

CHECKPOINT_NAME = CHECKPOINT
FORMAT = 4  # 4: the variant's stages in the config; 3: the plain state format; 2: pickled records; 1: a pickled Tracker


@dataclass
class LoopState:
    """Where the tracking loop stands: the next source position, the held-out positions so far, seconds spent."""

    next_position: int = 0
    held: list[int] = field(default_factory=list)
    elapsed: float = 0.0


CONFIG_CLASSES = class_table(*(c for c in vars(config).values() if isinstance(c, type)
                               and dataclasses.is_dataclass(c) and c.__module__ == config.__name__))
STATE_CLASSES = {**CONFIG_CLASSES, **class_table(
    Intrinsics, LoopState, FrameRecord, GlobalMap, MapAdam, DensifyStrategy, GaussianCloud, LocalModel, PoseSmoother,
    LandmarkFront, LoopCloser,
    NoiseConfig, GeometricDepthSource, NetworkDepthSource, NetworkDepth, StagesConfig)}
"""Every class a tracking run's checkpoint may hold (:mod:`rrto_slam.state`): nothing else is ever built from one."""


def checkpoint_path(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINT_NAME


def save_checkpoint(run_dir: Path, tracker, loop: LoopState, source) -> Path:
    """Write the checkpoint atomically (temporary file, fsync, rename). Returns its path."""
    path = checkpoint_path(run_dir)
    state = {"format": FORMAT, "version": __version__, "source": source_spec(source), "loop": loop,
             "config": tracker.cfg, "depth": tracker.depth, "tracker": tracker.state(),
             "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
    save_state(path, encode(state, STATE_CLASSES))
    return path


def load_checkpoint(run_dir: Path) -> dict:
    """Read ``RUN/checkpoint.pt``; raises :class:`InputError` when there is none or it is of another version."""
    path = checkpoint_path(run_dir)
    if not path.is_file():
        raise InputError(f"{run_dir}: no {CHECKPOINT_NAME} to resume from{RunFolder(run_dir).why_no_checkpoint()}")
    data = load_state(path)
    if not isinstance(data.get("format"), int):
        raise InputError(f"{path}: not an rrto-slam checkpoint")
    if data["format"] != FORMAT:
        raise InputError(f"{path}: a checkpoint of format {data['format']} (an earlier rrto-slam); this version "
                         f"resumes format {FORMAT} only: track the input again")
    if data.get("version") != __version__:
        raise InputError(f"{path}: written by rrto-slam {data.get('version')}, this is {__version__}; "
                         "resume with that version or track again")
    return decode_checkpoint(path, data, ("source", "loop", "config", "depth", "tracker", "torch_rng", "numpy_rng"),
                             STATE_CLASSES)


def decode_checkpoint(path: Path, data: dict, keys: tuple[str, ...], classes: dict[str, type]) -> dict:
    """The objects of a checkpoint's plain ``data``, which must hold ``keys``, built from ``classes`` alone;
    :class:`InputError` in one line for anything this version did not write."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(f"{path}: not a complete rrto-slam checkpoint (no {missing[0]!r})")
    try:
        return decode(data, classes)
    except Exception as exc:  # noqa: BLE001 - whatever the state holds, it is the same problem for the user
        raise InputError(f"{path}: a damaged or foreign checkpoint ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''}); track the input again") from None


def restore_random_state(state: dict) -> None:
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
