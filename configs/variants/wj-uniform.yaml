# Variant wj-uniform: the window refinement with L_cons, every transition weighted 1.
# Row 5 of docs/design.md section 2. --config and --set lay over it.
variant: wj-uniform
stages:
  motion_prior: false
  gate: false
  window: true
  consistency: uniform
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
