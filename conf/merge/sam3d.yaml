# SAM3D's merge as released (Pointcept/SegmentAnything3D sam3d.py), run by pipeline=sam3d only:
# each frame's valid-depth pixels voxelized at 5 cm with their 2D mask ids; frames merged pairwise
# (2t, 2t+1) level by level; points matched 1-NN within 1.5 voxels; each group relabelled to the
# other cloud's group it overlaps most when overlap / min(|a|,|b|) >= 0.5, one direction then the
# other (many-to-one, merges chain); unlabelled points take their match's label; groups < 50
# points dropped before each pair and at the end; the merged cloud re-voxelized; scene points
# take the label of their nearest merged point within 0.6 m. The superpoint ensemble
# (pcd_ensemble) is off, as in the released main script. OV-MAP's tree with SAM3D's min-ratio
# overlap is merge=ovmap with merge.rule=min_ratio, not this.
defaults:
  - /merge_sam3d_schema@_here_
  - _self_
# voxel_size: metres, frame and merged clouds
# match_radius: in voxels (7.5 cm)
# ratio: overlap / min(|a|,|b|)
# min_group_points: the release's th
# transfer_radius: metres, merged cloud → scene points
# depth_scale: the depth images' units per metre (ScanNet 1000) so the float32 depth is re-read as the
# release divides its uint16 PNG (d / 1000.0, float64); null = as given. experiment=baseline_sam3d: 1000.
