# @package _global_
# Every instance confidence (score=), ranked by the evaluator:
#   `ovmap experiment=ovmap_paper sweep=score` (experiments/scores.py scores them all from one run
#   per scene instead).
eval:
  uniform_scores: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      score.method: uniform,eq5,detection,confidence,agreement,views,support,retention,support_retention
