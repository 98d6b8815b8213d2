# Placeholder until SAM3D's released algorithm lands: SAM3D's ratio on OV-MAP's tree.
defaults:
  - merge_schema
  - _self_
rule: min_ratio
threshold: 0.5
compare: ge
refine_voxel: null
