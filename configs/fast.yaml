# Fewer iterations everywhere: quick looks at long sequences.
base: default
tracking:
  pyramid: [4, 2]
  gn_iters: [8, 4]
local:
  max_iters: 10
mapping:
  replay_iters: 3
