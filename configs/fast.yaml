# Fewer iterations everywhere: quick looks at long sequences.
base: default
tracking:
  pyramid: [4, 2]
  gn_iters: [8, 4]
local:
  max_iters: 10
mapping:
  replay_iters: 3
reliability:
  # with this preset's few iterations a backward solve from identity stops short of convergence often enough to
  # pull c_k under the gate on smooth motion; from the inverse of the forward solve's start it need not travel
  backward_init: inverse_init
