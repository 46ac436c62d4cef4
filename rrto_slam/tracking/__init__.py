"""Front end: local models of reference frames and relative pose tracking against them."""

from rrto_slam.tracking.local_model import LocalModel, build_local_model
from rrto_slam.tracking.pose import TrackResult, track_pose

__all__ = ["LocalModel", "TrackResult", "build_local_model", "track_pose"]
