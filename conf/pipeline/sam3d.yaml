# SAM3D as released: frame clouds (depth + 2D masks) → SAM3D's pairwise tree merge → labels on
# the scene points (→ optional superpoint ensemble). Needs merge=sam3d; see
# experiment=baseline_sam3d.
defaults:
  - /pipeline_sam3d_schema@_here_
  - _self_
depth: ${depth}
merge: ${merge}
superpoints: ${superpoints}  # used only with merge.ensemble=true
device: ${device}  # cpu | cuda | cuda:<i> | auto
