# @package _global_
# ovmap-live without a prior map: the cloud grows from the frames (live.cloud, a VoxelCloud),
# and the superpoints come from its kNN graph with normals turned towards the sensor, the
# Segmentator's convexity rule and the colour difference added to each edge's weight
# (superpoints=felzenszwalb_cloud with the grown cloud's view directions). k_thresh, knn and
# colour_weight were chosen on the `default` synthetic preset, seed 0
# (experiments/live_quality.py prints the table beside superpoints=none, the other choice that
# works on a grown cloud).
defaults:
  - override /superpoints: felzenszwalb_cloud
superpoints:
  k_thresh: 0.05
  knn: 8
  colour_weight: 0.5
live:
  prior: false
