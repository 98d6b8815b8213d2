# Replica (NICE-SLAM layout), the 8-scene protocol; OV-MAP uses every 10th frame.
defaults:
  - /dataset_replica_schema@_here_
  - _self_
root: ${oc.env:REPLICA_ROOT,data/replica}
scenes: null  # null = office0-4, room0-2 found under root
frame_stride: 10
max_frames: null
width: 1200
height: 680
fx: 600.0
fy: 600.0
cx: 599.5
cy: 339.5
depth_scale: 6553.5
gt_dir: null  # null = <root>/ground_truth when present
