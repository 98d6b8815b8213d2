# The embedded synthetic benchmark: procedural rooms (deterministic by seed), dense ScanNet-like
# mesh with per-vertex GT, lazily rendered RGB-D frames with switchable sensor artefacts.
# Presets: tiny (tests), default (demo), scannet (≈150k vertices, ≈300 frames at 640×480).
defaults:
  - /dataset_synthetic_schema@_here_
  - _self_
preset: default
seeds: [0]
preset_overrides: {}
artefacts:
  reflective_holes: true
  depth_noise: true
  max_range: true
  grazing_dropout: true
  boundary_dropout: true
