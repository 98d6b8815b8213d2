# Class-agnostic AP: every valid-class GT instance is one class "object" (the paper's zero-shot
# instance table); predictions are scored 1.0 each unless uniform_scores=false.
defaults:
  - /eval_schema@_here_
  - _self_
