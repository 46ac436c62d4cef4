# What a monocular run (a video, frames without depth) that ends with the bundle adjustment (the default variant)
# takes where no --config is given: the tracker at the fast preset's iterations. There the tracker's further
# iterations buy no accuracy: on the 7-Scenes video with no options, 0.0348 m ATE with either preset, 175 s
# against 253 s (docs/benchmarks.md). `--config default` tracks at the default's iterations.
base: fast
