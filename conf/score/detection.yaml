# score=detection: of the frames that see the instance, the share in which one of its merged 2D masks was
# detected (MaskClustering-style view consensus, with the merge's own membership).
# ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: detection
