# @package _global_
# SAM3D as released (Pointcept/SegmentAnything3D sam3d.py, its main script): the sensor's raw
# depth, SAM3D's own frame clouds and bidirectional many-to-one tree merge, labels carried to the
# scene within 0.6 m, no superpoint ensemble, the depth re-read as its uint16 millimetre PNGs
# divide (merge.depth_scale: 1000). Every instance scores 1.0. (The release takes every
# 20th ScanNet frame: with dataset=scannet add dataset.frame_stride=20.)
defaults:
  - override /pipeline: sam3d
  - override /depth: raw
  - override /merge: sam3d
  - override /superpoints: none
merge:
  ensemble: false
  depth_scale: 1000
eval:
  uniform_scores: true
