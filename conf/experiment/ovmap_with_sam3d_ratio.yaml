# @package _global_
# OV-MAP's pipeline (its tree, one-to-one greedy matching, superpoint voting) with SAM3D's
# overlap ratio |a∩b| / min(|a|,|b|) >= 0.5 in place of the paper's OR. This is what the
# framework called "the SAM3D rule" before; it is not SAM3D (that is experiment=baseline_sam3d):
# it isolates the effect of the ratio alone.
defaults:
  - ovmap_paper
merge:
  rule: min_ratio
  threshold: 0.5
  compare: ge
