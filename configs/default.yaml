# Default preset: the fast coarse-to-fine Levenberg-Marquardt tracker, with the depth term on for RGB-D input.
# The variant is the default of `track` (rrto-graph); `--variant NAME` picks another row of docs/design.md section 2.
tracking:
  solver: gn
  lambda_depth: 10.0
  lambda_depth_fine: 100.0  # the full-resolution level: colour finds the basin, depth settles the pose
  # the depth term compares surfaces only: not where a pixel's 3x3 neighbourhood spreads by more than 5 % of its depth
  # (an edge, whose bilinear look-up blends foreground and background)
  depth_edge: 0.05
  start_search_deg: [4.0, 8.0]  # a shaken gaze: also try the start turned by these yaw / pitch angles
  # a level stops once a step moves the image by less than 0.05 of its pixels: a coarse level need only hand the
  # pose to the next one, and the full-resolution steps that follow are a hundredth of a pixel
  tol_px: 0.05
  # on a wider image the forward and backward solves count it in pixels of a 160-pixel-wide one: at 640x480 they
  # stop below 0.2 of its pixels, the same image motion as a fraction of the width (at 0.05 of a 640-wide pixel they
  # ran to their caps for no accuracy; the window keeps 0.05 of the image's pixels, where the finer stop does pay)
  tol_px_width: 160
  # each Levenberg-Marquardt step up to twice as long as the damped one, by the cost's curvature along the step
  # before: the photometric cost is flatter than its Gauss-Newton model
  step_stretch: 2.0
local:
  max_iters: 100
  # twice the learning rates of 0.1.0 (default-v1), to a target 0.5 dB higher: a sharper local model in fewer steps
  psnr_target: 40.5
  lr_color: 0.04
  lr_opacity: 0.1
  lr_scale: 0.02
mapping:
  replay_iters: 10
window:
  # a pose the window has settled is not rendered again while the others converge
  hold_converged: true
graph:
  # the photometric / factor-solve alternation stops once the factor solve moves no window pose by 0.2 pixels (of a
  # 160-pixel-wide image): below that a second round moves the poses by as much again and lands where the first
  # did
  settle_px: 0.2
reliability:
  # the backward solve stops at 0.2 pixels (of a 160-pixel-wide image) where the forward one goes on to 0.05: c_k
  # compares the two transitions, whose cycle error is tenths of a pixel
  backward_tol_px: 0.2
