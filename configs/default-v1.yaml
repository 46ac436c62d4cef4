# The default preset as of rrto-slam 0.1.0, kept to measure speed-ups against (tools/bench_tracking.py
# --presets default-v1,default): the same tracking settings as `default` but every level refined until its step
# is below 1e-5 in tangent norm, the local model's learning rates and target of 0.1.0, and the PyTorch reference code for
# projection and depth look-ups, one stage after the other, the depth term on every measured pixel.
base: default
compiled_kernels: false
overlap_stages: false
tracking:
  tol_px: 0.0
  depth_edge: 0.0
  step_stretch: 1.0
window:
  hold_converged: false
reliability:
  backward_tol_px: null
graph:
  settle_px: null  # a second round wherever the factor solve moved a pose (tol_px is 0)
local:
  psnr_target: 40.0
  lr_color: 0.02
  lr_opacity: 0.05
  lr_scale: 0.01
