# @package _global_
# SAM3D as released plus its superpoint ensemble (pcd_ensemble): SAM3D's labels (groups < 20
# points dropped) fused with mesh segments, each segment joining the group it overlaps most when
# overlap / min(|group|, |segment|) >= 0.5, else an instance of its own. The release uses
# ScanNet's segs.json (Segmentator defaults kThresh 0.01, segMinVerts 20): felzenszwalb with
# those settings here, with the C++ binary's std::sort tie order; on ScanNet,
# superpoints=precomputed reads that very file.
defaults:
  - baseline_sam3d
  - override /superpoints: felzenszwalb
merge:
  ensemble: true
superpoints:
  k_thresh: 0.01
  seg_min_verts: 20
  tie_order: std_sort
