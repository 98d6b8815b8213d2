# OV-MAP's merge (paper Sec. III-B, eq. 2-3): frames merged pairwise (2t, 2t+1) level by level;
# OR = |a∩b| / max(|a|,|b|), a pair is a candidate when OR > threshold (compare: gt, the paper;
# ge = the released code's >=), candidates matched greedily one-to-one in descending OR.
# rule: ovmap (the paper's OR) | min_ratio (SAM3D's |a∩b| / min on this same tree — NOT SAM3D's
# algorithm, that is merge=sam3d) | iou (the released code's third criterion) | none.
defaults:
  - /merge_schema@_here_
  - _self_
threshold: 0.3  # the released evaluation setting; its build script used 0.2 (with compare: ge)
# skip_empty_frames: true = frames without groups leave the pairing (the released code)
