# Split spatially disconnected instances (DBSCAN), drop tiny ones, optional kNN smoothing.
defaults:
  - /postprocess_schema@_here_
  - _self_
# knn_rule: majority (ours: self and unassigned neighbours vote) | released (the released code)
# dbscan_backend: auto = numba (voxel grid) | kdtree: the same clusters
