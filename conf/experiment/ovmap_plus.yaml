# @package _global_
# OV-MAP plus ovmap's own changes beyond the paper (issue 16), each one a row of docs/fidelity.md:
# the paper's pipeline (experiment=ovmap_paper) with
#   - instances ranked by their support across views, discounted for what is left of a merged
#     group after voting (score=support_retention: sqrt(views) x vote agreement x
#     sqrt(retention)) instead of 1.0 each;
#   - semantic predictions ranked by that score times their class's CLIP similarity
#     (eval.semantic_score=product).
# experiments/scores.py has the table against the paper (and what else was tried).
defaults:
  - ovmap_paper
  - override /score: support_retention
  - _self_
eval:
  uniform_scores: false
  semantic_score: product
