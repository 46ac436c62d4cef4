# Variant rrto-graph-photometric-start: rrto-graph without the sparse-feature start.
# Row 10 of docs/design.md section 2. --config and --set lay over it.
variant: rrto-graph-photometric-start
stages:
  motion_prior: true
  gate: true
  window: true
  consistency: confidence
  graph: true
  features: false
bundle:
  enabled: true  # monocular input: the bundle adjustment after the last frame
landmarks:
  enabled: true  # monocular input: feature landmarks in the fixed-lag smoother
