# OV-MAP's merge (paper eq. 3-4): frames merged pairwise (2t, 2t+1) level by level;
# OR = |a∩b| / max(|a|,|b|) > threshold, greedy one-to-one in descending OR.
defaults:
  - merge_schema
  - _self_
rule: ovmap
threshold: 0.3
refine_voxel: null
