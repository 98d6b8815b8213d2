# @package _global_
# ovmap-live without a prior, the map on the grown cloud itself: no
# mesh beside the cloud, superpoints from the cloud's kNN graph with normals turned towards the
# sensor, the Segmentator's convexity rule and the colour difference added to each edge's weight
# (superpoints=felzenszwalb_cloud with the grown cloud's view directions; k_thresh, knn and
# color_weight chosen on the `default` synthetic preset, seed 0). Kept to compare with the
# grown mesh (experiments/live_quality.py).
defaults:
  - live_no_prior
  - override /superpoints: felzenszwalb_cloud
superpoints:
  k_thresh: 0.05
  knn: 8
  color_weight: 0.5
live:
  mesh: null
