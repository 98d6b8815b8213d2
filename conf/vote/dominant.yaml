# Dominant-group voting inside each superpoint (paper eq. 4).
defaults:
  - /vote_schema@_here_
  - _self_
