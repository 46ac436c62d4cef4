# Variant mp-gated: the previous transition as the start where its c_k reaches tau_c (step 4).
# Row 3 of docs/design.md section 2. --config and --set lay over it.
variant: mp-gated
stages:
  motion_prior: true
  gate: true
  window: false
  consistency: none
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
