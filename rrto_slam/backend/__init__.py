"""The SLAM back end (not the render backend): the paper's steps 3-6 as one object (:mod:`rrto_slam.backend.rrto`:
cycle confidence, the gated warm start, factor insertion, the window refinement / factor solve alternation), and
the parts it is built from: the reliability terms (``reliability.py``), the window refinement with frozen Gaussians
(``window.py``), the GTSAM fixed-lag pose smoother (``factor_graph.py``) and the monocular bundle adjustment after
the last frame (``bundle.py``). See docs/design.md section 1."""
