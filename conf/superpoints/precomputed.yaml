# The scene's own segments (ScanNet *.segs.json, loaded by the dataset into scene.superpoints).
defaults:
  - /superpoints_schema@_here_
  - _self_
method: precomputed
