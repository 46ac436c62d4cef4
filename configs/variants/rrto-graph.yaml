# Variant rrto-graph: the default: the paper's model with the GTSAM fixed-lag smoother, the sparse-feature start
# and, on monocular input, the bundle adjustment.
# Row 9 of docs/design.md section 2. --config and --set lay over it.
variant: rrto-graph
stages:
  motion_prior: true
  gate: true
  window: true
  consistency: confidence
  graph: true
  features: true
bundle:
  enabled: true  # monocular input: the bundle adjustment after the last frame
landmarks:
  enabled: true  # monocular input: feature landmarks in the fixed-lag smoother
