# ScanNet200 semantic AP (198 classes, head/common/tail): each instance takes the class whose CLIP prompt best matches
# its feature (needs embed=clip); every prediction scored 1.0 unless uniform_scores=false.
defaults:
  - /eval_schema@_here_
  - _self_
benchmark: scannet200
# What a prediction ranks by when uniform_scores=false: instance (the map's score=), similarity
# (its class's CLIP similarity, OpenMask3D's compute_classes_per_mask) or product (the two
# multiplied; experiment=ovmap_plus).
