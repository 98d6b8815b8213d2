# score=agreement: the mean share of its superpoints' votes the instance's group won in dominant voting.
# ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: agreement
