# Variant mp-ungated: the previous transition as every solve's start, whatever its confidence.
# Row 2 of docs/design.md section 2. --config and --set lay over it.
variant: mp-ungated
stages:
  motion_prior: true
  gate: false
  window: false
  consistency: none
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
