"""rrto-slam: COLMAP-free camera tracking and 3D Gaussian Splatting with reliability-regulated trajectory
optimisation and a GTSAM fixed-lag backend."""

__version__ = "0.1.0"
