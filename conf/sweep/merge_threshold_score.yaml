# @package _global_
# The merge's OR threshold against the instance confidence (score=), ranked by the evaluator:
#   `ovmap experiment=ovmap_paper sweep=merge_threshold_score`.
eval:
  uniform_scores: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      merge.threshold: 0.2,0.3,0.4,0.5
      score.method: uniform,eq5,views,support,support_retention
