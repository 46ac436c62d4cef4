# Variant rrto-graph-no-loops: rrto-graph without loop closure (docs/design.md section 1, step 7): the row that
# shows what loop closure adds. --config and --set lay over it.
variant: rrto-graph-no-loops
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
loops:
  enabled: false
