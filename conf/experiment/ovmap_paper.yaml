# @package _global_
# OV-MAP as in the paper: supplemented depth, OR-rule merge at 0.3 (the released evaluation
# setting), Felzenszwalb superpoints (kThresh 0.05, segMinVerts 20), voting, instances < 50
# points removed, class-agnostic AP with every prediction scored 1.0.
defaults:
  - override /pipeline: ovmap
  - override /depth: supplemented
  - override /merge: ovmap
  - override /superpoints: felzenszwalb
  - override /postprocess: default
merge:
  threshold: 0.3
postprocess:
  min_points: 50
eval:
  uniform_scores: true
