# Trivial baseline: every frame's masks lifted without merging; each point keeps its
# highest-scoring mask. The floor the OV-MAP pipeline must beat.
defaults:
  - /pipeline_frame_baseline_schema@_here_
  - _self_
lift: ${lift}
device: ${device}  # cpu | cuda | cuda:<i> | auto
