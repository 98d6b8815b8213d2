# @package _global_
# ovmap-live without a prior map: the cloud grows from the frames (live.cloud, a VoxelCloud),
# and the superpoints come from its kNN graph with normals turned towards the sensor and the
# Segmentator's convexity rule (superpoints=felzenszwalb_cloud with the grown cloud's view
# directions). k_thresh and knn were chosen on the `default` synthetic preset
# (experiments/live_quality.py prints the table; superpoints=none is the other choice that works
# on a grown cloud, better on the points the depth saw, worse over the whole mesh).
defaults:
  - override /superpoints: felzenszwalb_cloud
superpoints:
  k_thresh: 0.01
  knn: 8
live:
  prior: false
