# Felzenszwalb mesh segmentation on vertex normals, ScanNet Segmentator semantics
# (OV-MAP's choice: kThresh 0.05, segMinVerts 20).
defaults:
  - /superpoints_schema@_here_
  - _self_
method: felzenszwalb
k_thresh: 0.05
seg_min_verts: 20
