# Trivial baseline: every frame's masks lifted without merging; each point keeps its
# highest-scoring mask. The floor the OV-MAP pipeline must beat.
defaults:
  - /pipeline_frame_baseline_schema@_here_
  - _self_
lift: ${lift}
batch_size: 8
min_points: 100
log_every: 20
device: ${device}  # cpu | cuda | cuda:<i> | auto
