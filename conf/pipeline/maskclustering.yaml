# MaskClustering as released (PKU-EPIC/MaskClustering, CVPR 2024): every frame's 2D masks
# back-projected with the depth and claimed on the scene points by its 3 cm ball query, the
# view-consensus graph of all masks at once, its iterative clustering, DBSCAN split, detection-
# ratio point filter and removal of contained objects. Needs merge=maskclustering; see
# experiment=baseline_maskclustering.
defaults:
  - /pipeline_maskclustering_schema@_here_
  - _self_
depth: ${depth}
merge: ${merge}
device: ${device}  # cpu | cuda | cuda:<i> | auto (the depth stage; the rest runs on the CPU)
