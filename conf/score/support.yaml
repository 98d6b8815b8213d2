# score=support: sqrt(views) x agreement: how many views detected it, discounted by how much the votes on its
# points disagree (ovmap's; experiments/scores.py).
# ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: support
