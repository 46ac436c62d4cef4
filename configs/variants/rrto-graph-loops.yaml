# Variant rrto-graph-loops: rrto-graph with loop closure on RGB-D input (docs/design.md section 1, step 7; off in
# rrto-graph until it beats the run without on real data): the row that shows what it adds. --config and --set lay
# over it.
variant: rrto-graph-loops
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
  enabled: true
