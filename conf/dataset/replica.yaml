# Replica (NICE-SLAM layout), the 8-scene protocol; OV-MAP uses every 10th frame.
defaults:
  - /dataset_replica_schema@_here_
  - _self_
root: ${oc.env:REPLICA_ROOT,data/replica}
# scenes: null = office0-4, room0-2 found under root
# gt_dir: null = <root>/ground_truth when present
