# Your own posed RGB-D frames (docs/own-rgbd.md); a TSDF mesh is fused and cached when none is given.
defaults:
  - /dataset_folder_schema@_here_
  - _self_
