# score=support_retention: sqrt(views) x agreement x sqrt(retention): support discounted for instances
# that are what is left of a merged group after voting (ovmap's; experiment=ovmap_plus;
# experiments/scores.py). ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: support_retention
