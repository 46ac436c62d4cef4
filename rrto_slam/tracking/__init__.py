"""Front end: local models of reference frames and relative pose tracking against them.

What other packages may use is exported here: the solvers (``track_pose``, ``photometric_fit``), the local model,
the sparse-feature start (``feature_delta``), and the pieces the window refinement
(:mod:`rrto_slam.backend.window`) solves with: the per-level alignment (``AlignmentLevel``, ``level_config``,
``level_tolerance``, ``pixel_tolerance``, ``fd_steps``) and the Levenberg-Marquardt core.
"""

from rrto_slam.optim.lm import Linearization, levenberg_marquardt
from rrto_slam.tracking.features import FeatureEstimate, feature_delta
from rrto_slam.tracking.local_model import LocalModel, build_local_model
from rrto_slam.tracking.pose import (
    AlignmentLevel,
    TrackResult,
    fd_steps,
    level_config,
    level_tolerance,
    photometric_fit,
    pixel_tolerance,
    track_pose,
)

__all__ = ["AlignmentLevel", "FeatureEstimate", "Linearization", "LocalModel", "TrackResult", "build_local_model",
           "fd_steps", "feature_delta", "level_config", "level_tolerance", "levenberg_marquardt", "photometric_fit",
           "pixel_tolerance", "track_pose"]
