# The paper's protocol (Tanks and Temples preset): Adam on se(3), lr 1e-3, 300 iterations per frame; local model
# fit up to 1000 iterations with CF-3DGS's 35 dB early stop; L_photo = 0.8 L1 + 0.2 (1 - SSIM), no depth term.
tracking:
  solver: adam
  iters: 300
  lr: 0.001
  lambda_ssim: 0.2
  lambda_depth: 0.0
local:
  max_iters: 1000
  psnr_target: 35.0
  scale_factor: 1.0
mapping:
  replay_iters: 20
window:
  adam_iters: 30  # N_joint
