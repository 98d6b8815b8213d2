# No merging: every frame's 3D masks are kept as groups (voting alone decides).
defaults:
  - /merge_schema@_here_
  - _self_
rule: none
