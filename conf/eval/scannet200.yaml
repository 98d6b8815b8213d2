# ScanNet200 semantic AP (198 classes, head/common/tail): each instance takes the class whose CLIP prompt best matches
# its feature (needs embed=clip); every prediction scored 1.0 unless uniform_scores=false.
defaults:
  - /eval_schema@_here_
  - _self_
benchmark: scannet200
base: scannet200
uniform_scores: true
template: "a {} in a scene"
