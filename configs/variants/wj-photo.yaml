# Variant wj-photo: the window refinement, photometric only (step 6 without L_cons).
# Row 4 of docs/design.md section 2. --config and --set lay over it.
variant: wj-photo
stages:
  motion_prior: false
  gate: false
  window: true
  consistency: none
  graph: false
  features: false
bundle:
  enabled: false  # monocular input: the bundle adjustment after the last frame
