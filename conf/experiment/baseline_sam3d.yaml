# @package _global_
# SAM3D's merge rule (overlap / min >= 0.5, both directions) on the same lifted masks, points
# voting for themselves (no superpoints), groups < 50 points dropped.
defaults:
  - ovmap_paper
  - override /merge: sam3d
  - override /superpoints: none
