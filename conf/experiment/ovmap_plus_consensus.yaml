# @package _global_
# ovmap_plus's scores with MaskClustering's view-consensus clustering of all frames' masks
# (merge=consensus, ovmap.ops.consensus) in place of OV-MAP's pairwise tree merge, each mask's
# observations read on its superpoint evidence (merge.evidence=superpoint, beyond the release);
# superpoint voting, post-processing and the scores as ovmap_plus (not its tree's threshold:
# there is no tree). experiments/scores.py has the table against ovmap_plus. Not an improvement
# (issue 26): it gains over ovmap_plus with per-frame mask errors but loses with view-consistent
# ones on held-out scenes (it splits and merges more objects at the merge: experiments/README.md);
# an option for comparison, not a recommendation.
defaults:
  - ovmap_paper
  - override /score: support_retention
  - override /merge: consensus
  - _self_
merge:
  evidence: superpoint
eval:
  uniform_scores: false
  semantic_score: product
