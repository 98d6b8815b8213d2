# The unprojection lift with the released OV-MAP code's per-frame cleanup (ScanNet branch):
# voxelize each frame's cloud at 3 cm, kNN-20 label smoothing, then per mask: > 50 points and
# median world z < 2.5 m, DBSCAN (eps 0.1, min 5), pieces < 0.6 x the largest dropped (plus the
# largest label kept even when it is noise), unlabelled points removed; scene points take their
# nearest remaining point's mask within 3 cm, in the release's float64 arithmetic (precision).
# One departure stays: the size cut is computed per mask (the release computes it once, from
# the frame's first mask, a bug: dbscan_fraction_scope=frame, set by experiment=ovmap_reference).
# For the release's Replica branch: lift.smooth_k=0 lift.dbscan_min_points=8 lift.dbscan_small_eps=0.5
defaults:
  - /lift_unproject_schema@_here_
  - _self_
radius: 0.03
alpha: 1.0
beta: 1.0
min_points: 1
voxel_size: 0.03
smooth_k: 20
drop_unlabelled: true
dbscan: true
dbscan_eps: 0.1
dbscan_min_samples: 5
dbscan_min_points: 50
dbscan_max_median_z: 2.5
dbscan_median_of: world_z
dbscan_min_fraction: 0.6
dbscan_fraction_scope: mask
dbscan_noise_as_label: true
dbscan_small_eps: null
# precision: float32 = ours (tensor ops on the frames' float32 values); float64 = the released
# code's arithmetic (numpy float64 unprojection (u - cx) * d / fx, np.dot with the pose; the
# attach then takes the points as float32, as its GPU kNN). depth_scale (with float64): the
# depth images' units per metre (ScanNet 1000) so the depth is re-read as the release divides
# its uint16 PNG (d / 1000.0); null = as given. experiment=ovmap_reference: depth_scale 1000.
precision: float64
depth_scale: null
# voxel_order: the order of a frame's voxelized points: pixel (ours) or hash (the released
# Voxelize's: ascending FNV hash of the voxel, which decides DBSCAN's border points in the filter).
voxel_order: hash
