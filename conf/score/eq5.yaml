# score=eq5: the best view's eq. 5 score, alpha*pixels + beta*points (what maps carried before the score
# group existed; the paper's evaluation ignores it: eval.uniform_scores=true).
# ovmap.stages.score documents each method.
defaults:
  - /score_schema@_here_
  - _self_
method: eq5
