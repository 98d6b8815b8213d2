# The unprojection lift (lift=unproject) with the released OV-MAP code's per-frame cleanup
# (ScanNet branch): voxelize each frame's cloud at 3 cm, kNN-20 label smoothing, then per mask:
# > 50 points and median world z < 2.5 m, DBSCAN (eps 0.1, min 5), pieces < 0.6 x the largest
# dropped (plus the largest label kept even when it is noise), unlabelled points removed; scene
# points take their nearest remaining point's mask within 3 cm, in the release's float64
# arithmetic (precision) and its voxel order (hash).
# One departure stays: the size cut is computed per mask (the release computes it once, from
# the frame's first mask, a bug: mask_filter.fraction_scope=frame, set by experiment=ovmap_reference).
# For the release's Replica branch: lift.smooth_k=0 lift.mask_filter.min_points=8
# lift.mask_filter.small_eps=0.5
defaults:
  - unproject
  - _self_
voxel_size: 0.03
smooth_k: 20
drop_unlabelled: true
dbscan: true
precision: float64
voxel_order: hash
