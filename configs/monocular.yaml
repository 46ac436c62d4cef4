# What a monocular run (a video, frames without depth) that ends with the bundle adjustment (the default variant)
# takes where no --config is given: the tracker at the fast preset's iterations, and fewer in the window and the
# map's replay. There the further iterations buy no accuracy, the bundle adjustment places the frames in the end: on
# the 7-Scenes video with no options, 0.0348 m ATE and the same focal length with this preset or `--config default`,
# in a third of the time (docs/benchmarks.md). The local model keeps the fast preset's iterations: at 5 the
# calibrated 40-degree synthetic video (`python tools/bench_selfcal.py --fov 40`) lost its track (0.146 m ATE
# against 0.0049). `--config default` tracks at the default's iterations.
base: fast
window:
  gn_iters: [2]
mapping:
  replay_iters: 2
