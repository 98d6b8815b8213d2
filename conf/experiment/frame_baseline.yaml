# @package _global_
# The trivial baseline: each frame's masks lifted without merging, each point keeps its
# best-scoring mask.
defaults:
  - override /pipeline: frame_baseline
