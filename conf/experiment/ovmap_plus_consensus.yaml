# @package _global_
# experiment=ovmap_plus with MaskClustering's view-consensus clustering of all frames' masks
# (merge=consensus, ovmap.ops.consensus) in place of OV-MAP's pairwise tree merge; superpoint
# voting, post-processing and the scores as ovmap_plus. Not the default of ovmap_plus: on the
# synthetic scenes it was chosen against it loses (fewer frames: tiny has 20), on the 150-frame
# ScanNet-format scenes it wins; experiments/scores.py has the table.
defaults:
  - ovmap_plus
  - override /merge: consensus
  - _self_
