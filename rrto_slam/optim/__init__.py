"""The optimisers every stage shares: the Levenberg-Marquardt core of the pose solves and the window (``lm.py``) and
Adam for the Gaussians and the local model (``adam.py``)."""
