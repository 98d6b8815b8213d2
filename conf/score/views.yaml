# score=views: the number of 2D masks merged into the instance, one per frame that detected it
# (Open3DIS / OpenMask3D-style view counts).
# ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: views
