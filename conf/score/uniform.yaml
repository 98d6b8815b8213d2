# score=uniform: every instance 1.0: the paper's (its AP ranks nothing).
# ovmap.stages.score documents each method.
defaults:
  - /score_schema@_here_
  - _self_
method: uniform
