# @package _global_
# ovmap_plus with MaskClustering's view-consensus clustering of all frames' masks
# (merge=consensus, ovmap.ops.consensus) in place of OV-MAP's pairwise tree merge, each mask's
# observations read on its superpoint evidence (merge.evidence=superpoint, beyond the release);
# lift, superpoint voting, post-processing and the scores as ovmap_plus (not its tree's
# threshold: there is no tree). experiments/scores.py has the table against ovmap_plus. Not an
# improvement: it gains over ovmap_plus with per-frame mask errors but loses with
# view-consistent ones on held-out scenes (it splits and merges more objects at the merge:
# experiments/README.md); an option for comparison, not a recommendation.
# Composed from the groups directly (not from ovmap_plus, whose tree keys merge=consensus has not).
defaults:
  - override /pipeline: ovmap
  - override /depth: supplemented
  - override /lift: projection
  - override /merge: consensus
  - override /superpoints: felzenszwalb
  - override /postprocess: default
  - _self_
depth:
  rule: paper
merge:
  evidence: superpoint
postprocess:
  min_points: 50
eval:
  uniform_scores: false
  semantic_score: product
score:
  method: support_retention
