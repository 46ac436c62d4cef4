"""What ``track`` picks where no option says: the tracking size and which frames it tracks, from the input.

- **Size**: the tracker works at ``TRACK_WIDTH`` pixels across (160x120 for a 4:3 input, 160x90 for 16:9), the
  size every benchmark of docs/benchmarks.md tracks at; an input that narrow or narrower is tracked at its own size.
  Higher resolution goes where it pays: the monocular bundle adjustment finds its features at up to
  ``bundle.width`` pixels across (640), and ``refine`` trains at native size.
- **Frames**: a video is tracked at ``TRACKED_PER_SECOND`` frames per second of its own time (every 5th frame of a
  30 fps video, every 10th of 60 fps, every frame at 6 fps or less): neighbouring frames of a video are nearly the
  same image, and the bundle adjustment's tracks need the baseline; a short clip keeps at least
  ``MIN_TRACKED`` frames. Frames given as images (a dataset, a folder) are all tracked: they are a selection
  already.

Each choice is overridden by its option (``--resolution``, ``--stride``, or the config keys ``resolution`` and
``stride``), and recorded in run.json (``choices``); ``info INPUT`` prints the same line ``track`` logs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

TRACK_WIDTH = 160
TRACKED_PER_SECOND = 6.0
MIN_TRACKED = 12  # a short video is strided less, to keep this many frames
AUTO = "auto"


@dataclass
class InputChoices:
    stride: int
    resolution: tuple[int, int]
    reasons: list[str] = field(default_factory=list)  # one per automatic choice; empty where the options decided

    def line(self) -> str:
        w, h = self.resolution
        every = "every frame" if self.stride == 1 else f"every {_nth(self.stride)} frame"
        return f"tracking {w}x{h}, {every}" + (f" ({'; '.join(self.reasons)})"
                                                                         if self.reasons else "")

    def summary(self) -> dict:
        return {"stride": self.stride, "resolution": list(self.resolution), "reasons": list(self.reasons)}


def _nth(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def choose(native: tuple[int, int], fps: float | None, is_video: bool, stride=AUTO, resolution=AUTO,
           frames: int | None = None) -> InputChoices:
    """The stride and tracking size for an input of ``native`` size (width, height), frame rate ``fps`` (None:
    unknown) and ``frames`` frames (None: unknown); ``stride`` / ``resolution`` as the config has them (``auto``,
    or the user's value, which stands)."""
    reasons = []
    w0, h0 = native
    if resolution == AUTO:
        if w0 > TRACK_WIDTH:
            size = (TRACK_WIDTH, max(16, round(h0 * TRACK_WIDTH / w0)))
            reasons.append(f"the input is {w0}x{h0}: the tracker works at {TRACK_WIDTH} px across, the bundle "
                           "adjustment's features at up to 640")
        else:
            size = (w0, h0)
            reasons.append(f"the input's own {w0}x{h0}")
    elif resolution in (None, "native"):
        size = (w0, h0)
    else:
        from rrto_slam.data import parse_resolution

        size = parse_resolution(resolution)
    if stride == AUTO:
        if is_video and fps:
            stride = max(1, round(fps / TRACKED_PER_SECOND))
            short = frames is not None and stride > 1 and frames // stride < MIN_TRACKED
            if short:
                stride = max(1, frames // MIN_TRACKED)
                reasons.append(f"a short {fps:g} fps video ({frames} frames): at least {MIN_TRACKED} tracked")
            else:
                reasons.append(f"a {fps:g} fps video: about {TRACKED_PER_SECOND:g} tracked frames per second")
        else:
            stride = 1
            reasons.append("frames given as images: every one")
    return InputChoices(int(stride), size, reasons)
