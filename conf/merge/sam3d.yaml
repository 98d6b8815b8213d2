# SAM3D's rule on the same tree: overlap / min(|a|,|b|) >= 0.5 (symmetric, "both directions").
defaults:
  - merge_schema
  - _self_
rule: sam3d
threshold: 0.5
refine_voxel: null
