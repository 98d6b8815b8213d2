# Felzenszwalb mesh segmentation on vertex normals, ScanNet Segmentator semantics
# (OV-MAP's choice: kThresh 0.05, segMinVerts 20).
defaults:
  - /superpoints_schema@_here_
  - _self_
# Order of edges of exactly equal weight: stable (face order) or std_sort (libstdc++'s
# std::sort, the order of the Segmentator binary built with g++).
