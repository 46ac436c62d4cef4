"""Trajectory optimization, the SLAM back end (not the render backend): reliability of tracked transitions, window
refinement and the factor-graph smoother (DESIGN section 1, steps 3, 4, 6)."""
