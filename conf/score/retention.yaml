# score=retention: the share of its merged group's points the instance still holds after voting and
# post-processing (ovmap's; a group that lost most of its superpoints to another, or a piece split
# off, keeps little of it). ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: retention
