# The embedded synthetic benchmark: procedural rooms (deterministic by seed), dense ScanNet-like
# mesh with per-vertex GT, lazily rendered RGB-D frames with switchable sensor artefacts.
# Presets: tiny (tests), default (demo), scannet (≈150k vertices, ≈300 frames at 640×480).
defaults:
  - /dataset_synthetic_schema@_here_
  - _self_
preset_overrides: {}
# reconstructed (the default): the mesh a scan has, TSDF-fused from the frames'
# raw depth (2 cm voxels, only observed surfaces, touching objects one surface; fused with the preset's fuse_drift, 2 cm in
# `scannet`), GT aggregated over its Segmentator segments (kThresh 0.01, segMinVerts 20), which
# also come as the scene's superpoints (superpoints=precomputed). Frames are the same either way.
# exact: every object's complete gridded primitives (surfaces no frame sees included;
# make_synthetic_scene's own default).
mesh: reconstructed
artefacts:
  reflective_holes: true
  depth_noise: true
  max_range: true
  grazing_dropout: true
  boundary_dropout: true
