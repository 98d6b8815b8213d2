# Felzenszwalb superpoints of a bare cloud (no mesh): the Segmentator's graph segmentation on a
# k-nearest-neighbour graph with PCA normals, weights 1 - |n_i . n_j| (no convexity term: PCA
# normals have no sign). For clouds without faces, and for live maps grown from the frames.
defaults:
  - /superpoints_schema@_here_
  - _self_
method: felzenszwalb_cloud
# color_weight: > 0 adds the colour difference to each edge's weight (live_no_prior: 0.5)
