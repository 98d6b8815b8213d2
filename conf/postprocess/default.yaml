# Split spatially disconnected instances (DBSCAN), drop tiny ones, optional kNN smoothing.
defaults:
  - /postprocess_schema@_here_
  - _self_
dbscan_eps: 0.1
dbscan_min_samples: 5
min_points: 50
knn_smoothing_k: 0
knn_rule: majority  # majority (ours: self and unassigned neighbours vote) | released (the released code)
dbscan_backend: auto  # auto = numba (voxel grid) | kdtree: the same clusters
