# Lift 2D masks as the paper does (Sec. III-A): unproject each frame's valid-depth pixels
# (K^-1, pose) to world points carrying their mask id; every scene point joins the mask of its
# nearest pixel point within `radius` (1-NN, 3 cm, as the released code attaches them).
# Unlabelled pixels stay in the cloud: a scene point nearest to one joins no mask.
# The released per-frame cleanup is off here; lift=unproject_released turns it on, or switch
# any step alone: lift.voxel_size=0.03 lift.smooth_k=20 lift.drop_unlabelled=true lift.dbscan=true
defaults:
  - /lift_unproject_schema@_here_
  - _self_
# voxel_size: off; the released code: 0.03 (one point per voxel, the first pixel)
# smooth_k: off; the released code: 20 (the point itself left out, unlabelled neighbours ignored)
# drop_unlabelled: the released cleanup keeps labelled points only
# dbscan: the released per-mask filter, its settings in lift.mask_filter (they only matter when true;
#   ovmap.ops.lift.MaskFilter documents each):
# mask_filter.eps, min_samples: DBSCAN's radius (metres) and core size
# mask_filter.min_points: a mask needs more points than this (the released Replica branch: 8)
# mask_filter.max_median: metres; null = no cut
# mask_filter.median_of: world_z (the released code: height on ScanNet) | depth (camera z)
# mask_filter.min_fraction: pieces under this fraction of the mask's largest piece are dropped
# mask_filter.fraction_scope: mask | frame (the released bug: the frame's first mask sets the cut)
# mask_filter.noise_as_label: the released code: noise can set the cut and is kept when largest
# mask_filter.small_eps: the released code: 0.5 for masks of <= 30 points (Replica branch only)
# precision: float32 = ours (tensor ops on the frames' float32 values); float64 = the released
# code's arithmetic (numpy float64 unprojection (u - cx) * d / fx, np.dot with the pose; the
# attach then takes the points as float32, as its GPU kNN). depth_scale (with float64): the
# depth images' units per metre (ScanNet 1000) so the depth is re-read as the release divides
# its uint16 PNG (d / 1000.0); null = as given (lift=unproject_released: float64).
# voxel_order: the order of a frame's voxelized points: pixel (ours) or hash (the released
# Voxelize's: ascending FNV hash of the voxel, which decides DBSCAN's border points in the filter).
