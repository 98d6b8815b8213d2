# Your own posed RGB-D frames (docs/own-rgbd.md); a TSDF mesh is fused and cached when none is given.
defaults:
  - /dataset_folder_schema@_here_
  - _self_
root: ???
scenes: null
depth_scale: 1000.0
frame_stride: 1
max_frames: null
tsdf_voxel: 0.02
tsdf_trunc: 0.08
max_depth: 4.0
