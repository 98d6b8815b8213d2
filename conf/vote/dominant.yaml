# Dominant-group voting inside each superpoint (paper eq. 2).
defaults:
  - vote_schema
  - _self_
