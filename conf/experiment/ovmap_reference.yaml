# @package _global_
# OV-MAP as the authors' released code runs it (teamROBI/OV-MAP: ovmap.py, scripts/build_ovmap.sh),
# every switch set to the released column of docs/fidelity.md. It is experiment=ovmap_paper (which
# already follows the release wherever the paper is silent) with the release's own departures
# from what the paper states, and its bugs:
#   depth     supplemented where raw depth is 0 only (np.where(raw == 0, syn, raw)), not eq. (1);
#             the synthetic depth not from P but from the release's own dense cloud: every 10th
#             lifted frame's raw depth (world z <= 3 m, open3d's statistical and radius outlier
#             removal, within 8 cm of the scan) drawn one pixel per point with a z-buffer, and
#             truncated to whole millimetres as its uint16 PNG cache stores it (depth.round_mm;
#             false = the release's very first run, which uses the unrounded render);
#   merge     OR >= 0.2, not > (compare: ge); no quarter-voxel refinement (not in its merge);
#   lift      the DBSCAN piece cut of the frame's first mask used for all its masks (the bug);
#             depth re-read as its uint16 millimetre PNGs divide (lift.depth_scale: 1000).
# Shared with ovmap_paper (the release's where the paper is silent): the unproject lift with its
# per-frame cleanup in float64, ascending mask ids, OR tree over the frames that keep a mask,
# Segmentator superpoints, kNN-80 post smoothing, instances < 50 points removed.
# With real masks also give the released mask filters and extractor (their groups have to be
# chosen first, so they cannot be set here):
#   segmenter=precomputed segmenter.min_score=0.7 segmenter.border_frac=0.02
#   embed=clip embed.views=topk embed.encoder.model=ViT-L-14-336 embed.encoder.pretrained=openai
#   embed.sam.checkpoint=/weights/sam_vit_h_4b8939.pth
# What stays different from the release is listed in docs/fidelity.md (rows without a switch);
# scripts/fidelity/ovmap_release.py runs the release beside it and prints where they differ.
defaults:
  - ovmap_paper
depth:
  rule: fill_holes
  source: release_cloud
  round_mm: true
  cloud_depth_scale: 1000
lift:
  mask_filter:
    fraction_scope: frame
  depth_scale: 1000
merge:
  threshold: 0.2
  compare: ge
  refine_voxel: null
