# ScanNet v2: <root>/scans/<scene>/ (mesh, segs, aggregation, SensReader export) +
# <root>/scannetv2-labels.combined.tsv and scannetv2_{train,val,test}.txt.
defaults:
  - /dataset_scannet_schema@_here_
  - _self_
root: ${oc.env:SCANNET_ROOT,data/scannet}
# scenes: or [scene0011_00, ...]; given, it wins over split
split: val
# frame_stride: OV-MAP: every 10th frame
