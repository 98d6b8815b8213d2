# @package _global_
# ovmap-live without a prior map: the cloud grows from the frames (live.cloud, a VoxelCloud) and
# the masks are lifted onto it; beside it a TSDF is fused frame by frame (live.mesh, a
# TSDFMesh), and each snapshot extracts its mesh, segments it with the offline Segmentator
# (superpoints=felzenszwalb, the paper's), carries the groups from the cloud to the mesh's
# vertices and makes the map there (experiments/live_quality.py, table in
# experiments/README.md). live.mesh=null makes the map on the grown cloud itself (its
# superpoints then superpoints=felzenszwalb_cloud superpoints.knn=8 superpoints.color_weight=0.5;
# experiment=live_no_prior_cloud).
live:
  prior: false
  mesh:
    _target_: ovmap.ops.tsdf.TSDFMesh
    voxel: 0.02  # metres (ScanNet's vertex spacing)
    trunc: 0.06  # metres, 3 voxels
    max_depth: 4.0  # metres, as live.cloud.max_depth
    stride: 1  # every depth pixel (2 lost 3–22 AP on the development scenes)
    min_weight: 0.5
    block_count: 16384
