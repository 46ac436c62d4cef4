"""Data sources: everything that turns a path into a sequence of :class:`Frame` records."""

from rrto_slam.data.sources import (
    INVALID_DEPTH,
    ColmapSource,
    Frame,
    FrameSource,
    ImageFolderSource,
    SevenScenesSource,
    TumRgbdSource,
    VideoSource,
    detect_source,
    open_source,
    parse_resolution,
)

__all__ = [
    "INVALID_DEPTH", "ColmapSource", "Frame", "FrameSource", "ImageFolderSource", "SevenScenesSource",
    "TumRgbdSource", "VideoSource", "detect_source", "open_source", "parse_resolution",
]
