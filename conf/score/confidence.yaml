# score=confidence: the mean 2D confidence of the instance's merged masks (CropFormer's / SAM's scores).
# ovmap.stages.score documents each method.
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
method: confidence
