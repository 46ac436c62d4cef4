"""Hands committed frames to the global map, in order: inline, or on a thread of the map's own while the next
frame is tracked (docs/design.md section 1, step 5; ``overlap_stages``)."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor, wait

import torch

from rrto_slam.mapping.global_map import GlobalMap
from rrto_slam.records import FrameRecord
from rrto_slam.render.gaussians import GaussianCloud

Tensor = torch.Tensor


class MapFeed:
    """One frame in flight at most. ``beside``: whether the map may take a frame in on its own thread (where
    nothing before the next frame's own map update reads the map); ``timed(stage)``: the caller's stage timer."""

    def __init__(self, gmap: GlobalMap, beside: bool, timed):
        self.gmap, self.beside, self.timed = gmap, beside, timed
        self._pool: ThreadPoolExecutor | None = None
        self._job: Future | None = None

    def add(self, rec: FrameRecord, frames: list[tuple[Tensor, Tensor]], depth: Tensor,
            local: GaussianCloud | None) -> None:
        """Grow the map from ``rec``'s frame (its lifted ``depth``, its own fitted ``local`` model or None) and
        replay ``frames`` (image, world-to-camera pose); ``rec.inserted`` / ``rec.gaussians`` say what it did."""
        if not self.beside:
            self.take(rec, frames, depth, local)
            return
        self.wait()  # taken in order
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrto-map")
        self._job = self._pool.submit(self.take, rec, frames, depth, local)

    def take(self, rec: FrameRecord, frames, depth: Tensor, local: GaussianCloud | None) -> None:
        with self.timed("mapping"):
            rec.inserted = self.gmap.add_frame(frames, depth, local)
        rec.gaussians = len(self.gmap)

    def wait(self, raise_errors: bool = True) -> None:
        """Until the map has taken in every frame handed to it; re-raises what stopped it (``raise_errors`` false:
        a run already ending on another error only waits)."""
        job, self._job = self._job, None
        if job is None:
            return
        if raise_errors:
            job.result()
        else:
            wait([job])
