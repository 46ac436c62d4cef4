"""One record per tracked frame: what the tracker knows of it, and the frames.csv row it becomes.

The tracker (:class:`rrto_slam.pipeline.Tracker`) holds one list of :class:`FrameRecord` and is the only writer of
poses. The global map reads each frame's image and the pose it holds the frame at (``map_pose``) from the records
and only moves Gaussians; the fixed-lag smoother keeps its own estimates, which the tracker copies back into
``pose`` after each solve.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch

Tensor = torch.Tensor

FRAME_COLUMNS = ["index", "timestamp", "keyframe", "turn_rate_deg_s", "tracking_loss", "iterations", "converged",
                 "retried", "failed", "gate", "turned_start_deg", "feature_inliers", "feature_start",
                 "backward_iters", "c", "e_t", "e_t_norm", "e_r_deg", "feature_agreement", "confidence", "factor",
                 "window_rounds", "window_iters", "window_loss", "graph_px", "graph_px_last", "landmarks_seen",
                 "landmarks_new", "loop_candidates", "loop_to", "depth_model",
                 "depth_tri", "local_fit_iters", "local_psnr", "gaussians", "inserted", "ms"]
"""frames.csv, in column order; a value the frame does not have (frame 0's confidence, ...) is left empty."""


@dataclass
class FrameRecord:
    """A tracked frame.

    Poses are world-to-camera (4, 4) float64. ``pose`` is the current estimate (committed, then refined by the
    window and the smoother); ``map_pose`` is where the global map holds the frame: the committed pose, then the
    refined one each time the map follows a refinement (``mapping.follow_refined``). ``delta`` is the tracked
    ``Delta_hat_{k-1->k}`` and ``confidence`` its c_k (None where the variant computes none). ``rgb`` (H, W, 3) is
    kept for the map's replay; ``depth`` (H, W) only while the frame can be in the window.

    A frame between keyframes (``keyframe_every`` > 1) has ``anchor``: the position among the keyframe records of
    the keyframe it was tracked against. Its ``delta`` is then ``Delta_hat_{anchor->k}`` and its pose that transition
    composed with the anchor's current pose; it is in no window, graph or map, and keeps no image.
    """

    index: int  # the source's own frame number
    position: int  # position in the source after stride (held-out views count)
    timestamp: float
    pose: Tensor
    map_pose: Tensor
    rgb: Tensor
    depth: Tensor | None = None
    delta: Tensor | None = None
    confidence: float | None = None
    gt_c2w: np.ndarray | None = None
    turn_rate_deg_s: float | None = None  # the angular speed its rolling-shutter rectification measured
    # forward tracking: loss, iterations, whether it converged, the gate's decision, retry and failure, gaze turn
    tracking_loss: float | None = None
    iterations: int | None = None
    converged: bool | None = None
    gate: str | None = None  # "identity", "prior", "fallback"
    retried: bool | None = None
    failed: bool | None = None
    turned_start_deg: float | None = None
    # the sparse-feature start: PnP inliers (0: no estimate), and whether the solve started from it
    feature_inliers: int | None = None
    feature_start: bool | None = None
    # the backward solve and the cycle behind c_k
    backward_iters: int | None = None
    c: float | None = None
    e_t: float | None = None
    e_t_norm: float | None = None
    e_r_deg: float | None = None
    feature_agreement: float | None = None  # a_k: how well the tracked transition explains the PnP inliers
    factor: str | None = None  # "between" or "weak"
    # window refinement
    window_rounds: int | None = None
    window_iters: int | None = None
    window_loss: float | None = None
    # the factor solve after the first and the last photometric round: its largest image motion of a window pose,
    # pixels of a ``tracking.tol_px_width``-wide image (the last empty after one round)
    graph_px: float | None = None
    graph_px_last: float | None = None
    # feature landmarks (monocular, ``landmarks.enabled``): those the frame sees again, those it starts
    landmarks_seen: int | None = None
    landmarks_new: int | None = None
    # loop closure: older keyframes like this one that were checked, and the one a loop edge was accepted to
    loop_candidates: int | None = None
    loop_to: int | None = None
    # the frame's depth (monocular: share from the rendered model / triangulated) and local model
    depth_model: float | None = None
    depth_tri: float | None = None
    local_fit_iters: int | None = None
    local_psnr: float | None = None
    gaussians: int | None = None
    inserted: int | None = None
    ms: float | None = None
    anchor: int | None = None  # a frame between keyframes: its keyframe's record index (None: a keyframe)

    @property
    def keyframe(self) -> bool:
        return self.anchor is None

    def to_row(self) -> dict:
        """The frames.csv columns the frame has values for."""
        return {c: getattr(self, c) for c in FRAME_COLUMNS if getattr(self, c) is not None}

    def update(self, **values) -> None:
        for key, value in values.items():
            if key not in _FIELDS:
                raise AttributeError(f"FrameRecord has no field {key!r}")
            setattr(self, key, value)


_FIELDS = {f.name for f in fields(FrameRecord)}


@dataclass
class RunResult:
    """What a finished run produced: camera-to-world poses per tracked frame and summary figures."""

    timestamps: np.ndarray
    poses_c2w: np.ndarray
    gt_c2w: list[np.ndarray | None]
    rows: list[dict] = field(default_factory=list)
    deltas: list[np.ndarray | None] = field(default_factory=list)  # tracked Delta_hat_{k-1->k} (world-to-camera)
    confidences: list[float | None] = field(default_factory=list)  # c_k, where the variant computes it
    summary: dict = field(default_factory=dict)
    # per frame: a keyframe (``keyframe_every``); a frame between keyframes has its delta from its keyframe
    keyframes: list[bool] = field(default_factory=list)
