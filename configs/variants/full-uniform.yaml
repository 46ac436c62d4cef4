# Variant full-uniform: the gated warm start and the window with uniform weights.
# Row 7 of docs/design.md section 2. --config and --set lay over it.
variant: full-uniform
stages:
  motion_prior: true
  gate: true
  window: true
  consistency: uniform
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
