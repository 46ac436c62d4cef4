"""Trajectories: timestamped camera-to-world poses, and pairing them by time (as evo's ``PoseTrajectory3D``).

A :class:`Trajectory` is what a run, a TUM file or a dataset's reference poses are; metrics
(:mod:`rrto_slam.evaluation`) take two of them matched pose for pose. Association follows evo: each pose of the
trajectory with fewer poses takes the nearest pose of the other within ``max_diff`` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rrto_slam.geometry import umeyama


def associate(query: np.ndarray, reference: np.ndarray, max_difference: float) -> np.ndarray:
    """For each query timestamp the index of the nearest reference timestamp, or -1 beyond ``max_difference``."""
    reference = np.asarray(reference, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if reference.size == 0:
        return np.full(len(query), -1)
    order = np.argsort(reference)
    ref_sorted = reference[order]
    pos = np.clip(np.searchsorted(ref_sorted, query), 0, len(ref_sorted) - 1)
    left = np.clip(pos - 1, 0, len(ref_sorted) - 1)
    pick = np.where(np.abs(ref_sorted[left] - query) <= np.abs(ref_sorted[pos] - query), left, pos)
    idx = order[pick]
    return np.where(np.abs(reference[idx] - query) <= max_difference, idx, -1)


@dataclass
class Trajectory:
    """``timestamps`` (N,) seconds and camera-to-world ``poses`` (N, 4, 4) float64."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(f"{len(self.timestamps)} timestamps for {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, index) -> Trajectory:
        return Trajectory(self.timestamps[index], self.poses[index])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def path_length(self) -> float:
        """Summed distance between consecutive camera centres."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def association(self, other: Trajectory, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(into self, into other)`` of the pairs :meth:`associate` forms."""
        if len(other) > len(self):
            idx = associate(self.timestamps, other.timestamps, max_diff)
            keep = idx >= 0
            return np.flatnonzero(keep), idx[keep]
        idx = associate(other.timestamps, self.timestamps, max_diff)
        keep = idx >= 0
        return idx[keep], np.flatnonzero(keep)

    def associate(self, other: Trajectory, max_diff: float = 0.01) -> tuple[Trajectory, Trajectory]:
        """``(self, other)`` cut to the poses that pair up by timestamp within ``max_diff`` seconds."""
        mine, theirs = self.association(other, max_diff)
        return self[mine], other[theirs]

    def aligned_to(self, other: Trajectory, mode: str = "sim3") -> Trajectory:
        """This trajectory moved (``se3``) or moved and scaled (``sim3``) onto ``other``, matched pose for pose, by
        Umeyama on the camera centres; ``none`` leaves it as it is."""
        if len(other) != len(self):
            raise ValueError(f"align {len(self)} poses to {len(other)}: associate them first")
        return Trajectory(self.timestamps, align_trajectory(self.poses, other.poses, mode))

    @classmethod
    def read_tum(cls, path: str | Path) -> Trajectory:
        from rrto_slam.file_interface import read_tum_trajectory

        return cls(*read_tum_trajectory(path))

    def write_tum(self, path: str | Path) -> None:
        from rrto_slam.file_interface import write_tum_trajectory

        write_tum_trajectory(path, self.timestamps, self.poses)


ALIGNMENTS = ("se3", "sim3", "none")


def align_trajectory(est_c2w: np.ndarray, ref_c2w: np.ndarray, mode: str = "sim3") -> np.ndarray:
    """``est`` poses moved (and for 'sim3' scaled) onto ``ref`` by Umeyama on the positions."""
    if mode not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {mode!r}; choose one of {', '.join(ALIGNMENTS)}")
    est = np.array(est_c2w, np.float64)
    if mode == "none":
        return est
    s, r, t = umeyama(est[:, :3, 3], np.asarray(ref_c2w)[:, :3, 3], with_scale=(mode == "sim3"))
    est[:, :3, 3] = s * est[:, :3, 3] @ r.T + t
    est[:, :3, :3] = r @ est[:, :3, :3]
    return est
