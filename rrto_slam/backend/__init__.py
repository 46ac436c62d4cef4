"""Backend: reliability of tracked transitions and the factor-graph smoother (DESIGN section 1, steps 3, 4, 6)."""
