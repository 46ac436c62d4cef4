# Variant: the pure photometric baseline (CF-3DGS): identity initialisation, no cycle check, no window,
# no factor graph. Only the variant switch lives here, so it combines with any solver preset.
variant: photometric
