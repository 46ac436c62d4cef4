# Variant wj-fb: the window refinement with L_cons weighted by c_k.
# Row 6 of docs/design.md section 2. --config and --set lay over it.
variant: wj-fb
stages:
  motion_prior: false
  gate: false
  window: true
  consistency: confidence
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
