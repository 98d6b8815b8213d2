# MaskClustering's view-consensus clustering (PKU-EPIC/MaskClustering graph/, as released) of
# every frame's lifted masks at once, in place of OV-MAP's pairwise tree; the clusters then go
# through OV-MAP's superpoint voting and post-processing (ovmap.ops.consensus; not the
# MaskClustering pipeline: its back-projection and post-processing are not used). A mask is seen
# by a frame that labels >= visible_threshold of its points (or >= disappear_points of them),
# contained there when one mask holds > contained_threshold of those; masks split in
# > undersegment_threshold of their views are dropped as under-segmented; nodes are joined when
# >= consensus_threshold of the frames observing both contain both in one mask, over observer
# thresholds from the 95th percentile down. MaskClustering's ScanNet settings.
# evidence: which of a mask's points the observations read — all (the release) or superpoint
# (only those in superpoints where the mask holds the most of its frame's labelled points, so a
# thin object's depth-test spill onto the surface it touches does not make it look split;
# beyond the release, docs/fidelity.md; experiment=ovmap_plus_consensus sets it).
defaults:
  - /merge_consensus_schema@_here_
  - _self_
# disappear_points: hard-coded in the release
