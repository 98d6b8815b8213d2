# @package _global_
# OV-MAP plus ovmap's own changes beyond the paper (issues 16 and 26), each one a row of
# docs/fidelity.md marked "ovmap_plus": the paper's pipeline (experiment=ovmap_paper) with
#   - instances ranked by their support across views, discounted for what is left of a merged
#     group after voting (score=support_retention: sqrt(views) x vote agreement x
#     sqrt(retention)) instead of 1.0 each;
#   - semantic predictions ranked by that score times their class's CLIP similarity
#     (eval.semantic_score=product);
#   - frames' groups merged at OR > 0.1 instead of 0.3 (issue 26: with view-consistent mask
#     errors most lost instances are split at the merge; 0.1 gains on held-out scenes with both
#     error models).
# experiments/scores.py has the table against the paper (and what else was tried).
defaults:
  - ovmap_paper
  - override /score: support_retention
  - _self_
merge:
  threshold: 0.1
eval:
  uniform_scores: false
  semantic_score: product
