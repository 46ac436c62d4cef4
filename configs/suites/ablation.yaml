# The paper's ablation (RRTO, Table of variants) plus the pure photometric baseline and the factor-graph variant:
# every variant below on every sequence, one table.
#
#   rrto-slam sweep configs/suites/ablation.yaml --out ablation --sequence data/seq_a --sequence data/seq_b
#
# --sequence replaces the list below; or list the sequences here, each with any track option by its long name
# (paths relative to this file), e.g.
#   sequences:
#     - {path: ../../data/7scenes-redkitchen-dev, stride: 5, resolution: 160x120}
#     - {path: ../../videos/b.mp4, intrinsics: "500,500,320,240", gt: ../../videos/b_groundtruth.txt}
sequences: []
variants: [photometric, mp-ungated, mp-gated, wj-photo, wj-uniform, wj-fb, full-uniform, rrto, rrto-graph]
seeds: [0]
