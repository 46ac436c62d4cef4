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

A checkpoint is a pickle: load only checkpoints you wrote yourself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rrto_slam import __version__
from rrto_slam.errors import InputError
from rrto_slam.file_interface import atomic_write
from rrto_slam.run_folder import CHECKPOINT, RunFolder, source_spec

CHECKPOINT_NAME = CHECKPOINT
FORMAT = 2  # 2: frame records and the models (1: a pickled Tracker)


@dataclass
class LoopState:
    """Where the tracking loop stands: the next source position, the held-out positions so far, seconds spent."""

    next_position: int = 0
    held: list[int] = field(default_factory=list)
    elapsed: float = 0.0


def checkpoint_path(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINT_NAME


def save_checkpoint(run_dir: Path, tracker, loop: LoopState, source) -> Path:
    """Write the checkpoint atomically (temporary file, fsync, rename). Returns its path."""
    path = checkpoint_path(run_dir)
    state = {"format": FORMAT, "version": __version__, "source": source_spec(source), "loop": loop,
             "config": tracker.cfg, "depth": tracker.depth, "tracker": tracker.state(),
             "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}
    with atomic_write(path, "wb") as f:
        torch.save(state, f)
    return path


def load_checkpoint(run_dir: Path) -> dict:
    """Read ``RUN/checkpoint.pt``; raises :class:`InputError` when there is none or it is of another version."""
    path = checkpoint_path(run_dir)
    if not path.is_file():
        meta = RunFolder(run_dir).read_meta()
        status = meta["status"] if meta else None
        why = f" (run.json says the run is {status})" if status else ""
        raise InputError(f"{run_dir}: no {CHECKPOINT_NAME} to resume from{why}")
    try:
        # a run tracked on a GPU resumes there; without one its tensors load to the host, and the run's device is
        # refused where it is checked (:func:`rrto_slam.pipeline.resume_run`)
        state = torch.load(path, weights_only=False, map_location=None if torch.cuda.is_available() else "cpu")
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is the same problem for the user
        raise InputError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or "format" not in state:
        raise InputError(f"{path}: not an rrto-slam checkpoint")
    if state["format"] != FORMAT:
        raise InputError(f"{path}: a checkpoint of format {state['format']} (an earlier rrto-slam); this version "
                         f"resumes format {FORMAT} only: track the input again")
    if state.get("version") != __version__:
        raise InputError(f"{path}: written by rrto-slam {state.get('version')}, this is {__version__}; "
                         "resume with that version or track again")
    return state


def restore_random_state(state: dict) -> None:
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
