"""Depth sources for monocular input: what the tracker lifts each committed frame's local model with.

Two sources share one call, ``depth_source(rgb, pose, history, render, median_depth, lookahead) -> (depth, info)``:

* :class:`GeometricDepthSource` (``--depth geometric``, the default without a sensor): frame 0 from the initial pair
  (:func:`rrto_slam.depth.geometric.initial_depth`), later frames from the global model at the committed pose,
  completed by triangulation against the farthest of the recent frames (:func:`complete_depth`);
* :class:`NetworkDepthSource` (``--depth network:NAME``): the network's depth, scaled to median 1 on frame 0 and
  to the global model's rendered depth afterwards.

``history`` holds ``(rgb, world-to-camera pose)`` of the recent committed frames, oldest first; ``render(pose)``
returns the global model's ``(depth, alpha)`` at a pose (None before the model exists); ``median_depth`` is the
latest local model's median depth; ``lookahead(n)`` gives the next n ``(position, rgb)`` pairs (frame 0 only).
Depth is 0 where nothing reliable is known; ``info`` is what frames.csv records about it.
"""

from __future__ import annotations

import numpy as np
import torch

from rrto_slam.camera import Intrinsics
from rrto_slam.config import Config, parse_depth
from rrto_slam.depth import valid_mask
from rrto_slam.depth.geometric import complete_depth, initial_depth
from rrto_slam.devices import to_host
from rrto_slam.geometry import invert


def make_depth_source(depth: str, cam: Intrinsics, cfg: Config):
    """The reference-depth source for a depth mode, or None for ``sensor`` (the input's own depth)."""
    mode, name = parse_depth(depth)
    if mode == "sensor":
        return None
    if mode == "network":
        return NetworkDepthSource(name, cfg)
    return GeometricDepthSource(cam, cfg)


def keyframes_ahead(lookahead, every: int):
    """``lookahead`` (the next n frames) narrowed to the frames that will be keyframes, every ``every``-th
    (``keyframe_every``): the monocular initial pair is searched among them, as at that multiple of the stride (at
    30 fps the next 12 frames are too short a baseline)."""
    if lookahead is None or every <= 1:
        return lookahead

    def ahead(n: int) -> list:
        return lookahead(n * every)[every - 1::every]

    return ahead


class GeometricDepthSource:
    def __init__(self, cam: Intrinsics, cfg: Config):
        self.cam, self.cfg, self.seed = cam, cfg.geometric, cfg.seed
        self.init_pair: dict | None = None

    def __call__(self, rgb: np.ndarray, pose: torch.Tensor, history: list, render, median_depth: float,
                 lookahead) -> tuple[np.ndarray, dict]:
        g = self.cfg
        if not history:
            pair = initial_depth(rgb, lookahead(g.init_max_frames) if lookahead else [], self.cam, g, self.seed)
            self.init_pair = {"partner_position": pair.partner, "median_parallax_deg": pair.median_parallax_deg,
                              "valid_fraction": pair.valid_fraction}
            return pair.depth, {"depth_model": 0.0, "depth_tri": pair.valid_fraction}
        rendered, alpha = render(pose) if render is not None else (None, None)
        earlier = self._partner(pose, history, median_depth)
        if earlier is None:  # no baseline (a turn on the spot, a pause): the model's depth alone
            out, info = complete_depth(rendered, alpha, rgb, None, None, self.cam, g)
        else:
            earlier_rgb, earlier_pose = history[earlier]
            out, info = complete_depth(rendered, alpha, rgb, to_host(earlier_rgb),
                                       (earlier_pose @ invert(pose)).numpy(), self.cam, g)
        if not valid_mask(out).any():  # nothing reliable at all: flat, at the scene's depth
            out = np.full_like(out, median_depth)
        return out, {"depth_model": info["rendered"], "depth_tri": info["triangulated"]}

    def _partner(self, pose: torch.Tensor, history: list, median_depth: float) -> int | None:
        """Index into ``history`` of the frame farthest from ``pose`` (camera centres) among the last
        ``baseline_frames``, if that baseline reaches ``min_baseline`` times the scene depth; None otherwise."""
        centre = invert(pose)[:3, 3]
        recent = range(max(0, len(history) - self.cfg.baseline_frames), len(history))
        dists = {i: float((invert(history[i][1])[:3, 3] - centre).norm()) for i in recent}
        far = max(sorted(dists, reverse=True), key=dists.get)  # ties: the most recent
        return far if dists[far] >= self.cfg.min_baseline * median_depth else None


class NetworkDepthSource:
    def __init__(self, name: str, cfg: Config):
        from rrto_slam.depth.network import NetworkDepth

        n = cfg.network
        self.net = NetworkDepth(name, n.input_size, n.disparity_scale, n.disparity_shift, cfg.device)
        self.cfg = cfg.geometric
        self.ratio = 1.0  # the last scale that brought a prediction to the global model's
        self.init_pair = None

    def __call__(self, rgb: np.ndarray, pose: torch.Tensor, history: list, render, median_depth: float,
                 lookahead) -> tuple[np.ndarray, dict]:
        from rrto_slam.depth.network import to_model_scale

        pred = self.net(rgb)
        if not history:
            self.ratio = 1.0 / float(np.median(pred))
            return pred * self.ratio, {"depth_model": 0.0}
        rendered, alpha = render(pose) if render is not None else (None, None)
        scaled, ratio = to_model_scale(pred, rendered, alpha, self.cfg.coverage_alpha, self.cfg.min_overlap)
        if ratio is None:  # the model does not see this frame: keep the last scale
            scaled = pred * self.ratio
        else:
            self.ratio = ratio
        covered = float((alpha >= self.cfg.coverage_alpha).mean()) if alpha is not None else 0.0
        return scaled, {"depth_model": covered}
