# The OV-MAP pipeline: depth → lift → tree merge → superpoint voting → post-processing → scores.
defaults:
  - /pipeline_ovmap_schema@_here_
  - _self_
depth: ${depth}
lift: ${lift}
merge: ${merge}
superpoints: ${superpoints}
vote: ${vote}
postprocess: ${postprocess}
score: ${score}
device: ${device}  # cpu | cuda | cuda:<i> | auto
