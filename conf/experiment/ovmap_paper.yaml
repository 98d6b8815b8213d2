# @package _global_
# OV-MAP as in the paper: supplemented depth, OR-rule merge at 0.3 (the released evaluation
# setting; merge=ovmap's default, so that merge=consensus can replace it), Felzenszwalb
# superpoints (kThresh 0.05, segMinVerts 20), voting, instances < 50 points removed,
# class-agnostic AP with every prediction scored 1.0.
defaults:
  - override /pipeline: ovmap
  - override /depth: supplemented
  - override /merge: ovmap
  - override /superpoints: felzenszwalb
  - override /postprocess: default
postprocess:
  min_points: 50
eval:
  uniform_scores: true
