# Variant photometric: the pure photometric baseline (CF-3DGS): every solve from identity, no confidence, no window.
# Row 1 of docs/design.md section 2. --config and --set lay over it.
variant: photometric
stages:
  motion_prior: false
  gate: false
  window: false
  consistency: none
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
