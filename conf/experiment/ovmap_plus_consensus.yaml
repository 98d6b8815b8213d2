# @package _global_
# experiment=ovmap_plus with MaskClustering's view-consensus clustering of all frames' masks
# (merge=consensus, ovmap.ops.consensus) in place of OV-MAP's pairwise tree merge, each mask's
# observations read on its superpoint evidence (merge.evidence=superpoint, beyond the release);
# superpoint voting, post-processing and the scores as ovmap_plus. experiments/scores.py has
# the table against ovmap_plus; experiments/README.md (issue 16) says why it is not
# ovmap_plus's default.
defaults:
  - ovmap_plus
  - override /merge: consensus
  - _self_
merge:
  evidence: superpoint
