# No superpoints: every point votes for itself (ablation).
defaults:
  - /superpoints_schema@_here_
  - _self_
method: none
