# Variant rrto: the paper's full model: the gated warm start and the window weighted by c_k.
# Row 8 of docs/design.md section 2. --config and --set lay over it.
variant: rrto
stages:
  motion_prior: true
  gate: true
  window: true
  consistency: confidence
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
