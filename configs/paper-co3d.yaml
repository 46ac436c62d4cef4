# The paper's protocol, CO3D preset: as Tanks and Temples, with N_joint = 100 window iterations.
base: paper-tanks
window:
  adam_iters: 100
