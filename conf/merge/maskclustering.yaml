# MaskClustering's whole merge as released (PKU-EPIC/MaskClustering: utils/mask_backprojection.py,
# graph/, utils/post_process.py), run by pipeline=maskclustering only (ovmap.ops.maskclustering;
# merge=consensus is its graph alone inside OV-MAP). The release's ScanNet config and its
# hard-coded constants:
defaults:
  - /merge_maskclustering_schema@_here_
  - _self_
# visible_threshold: share of a mask's points a frame labels to see it
# contained_threshold: share one mask of a frame holds to contain it (>)
# undersegment_threshold: share of its views a mask may be split in (>)
# consensus_threshold: view consensus rate that joins two clusters (ScanNet++: 1)
# disappear_points: labelled points that see a mask regardless (hard-coded)
# point_filter: detection ratio a point must exceed (OVIR-3D's)
# coverage: share of a mask's points that must claim a scene point
# radius: metres: ball query and the mask's voxel down-sample
# few_points: fewest points a mask keeps, before and after down-sampling
# depth_trunc: metres
# overlap: share inside another that drops an object
# depth_scale: the float32 depth re-read as the release divides its uint16 PNGs (d / 1000.0, float64);
# null = as given.
# mask_grid: released (OpenCV nearest resize of the colour-grid mask to the depth size, the
# release's) or intrinsics (through both intrinsics, pixel centres: ovmap's lift).
