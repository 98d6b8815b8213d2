# Each instance's confidence, one stage with score.method (ovmap.stages.score documents each):
#   eq5 (the default)  the best view's eq. 5 score, alpha*pixels + beta*points (the paper's
#                      evaluation ignores it: eval.uniform_scores=true)
#   uniform            every instance 1.0: the paper's (its AP ranks nothing)
#   views              the number of 2D masks merged into the instance, one per frame that
#                      detected it (Open3DIS / OpenMask3D-style view counts)
#   agreement          the mean share of its superpoints' votes the instance's group won in
#                      dominant voting
#   confidence         the mean 2D confidence of the instance's merged masks (CropFormer's / SAM's)
#   detection          of the frames that see the instance, the share in which one of its merged
#                      2D masks was detected (MaskClustering-style view consensus, with the merge's
#                      own membership); its visibility test's depth_tolerance follows the lift's
#   retention          the share of its merged group's points the instance still holds after
#                      voting and post-processing (ovmap's)
#   support            sqrt(views) x agreement (ovmap's; experiments/scores.py)
#   support_retention  sqrt(views) x agreement x sqrt(retention) (ovmap's; experiment=ovmap_plus)
# The evaluation ranks by it only with eval.uniform_scores=false (the paper's evaluation scores
# every prediction 1.0; the job warns when a ranking score would be ignored).
defaults:
  - /score_schema@_here_
  - _self_
