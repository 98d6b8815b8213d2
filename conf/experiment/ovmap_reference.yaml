# @package _global_
# OV-MAP as the authors' released code runs it (teamROBI/OV-MAP: ovmap.py, scripts/build_ovmap.sh),
# every switch set to the released column of docs/fidelity.md:
#   depth     supplemented, synthetic depth only where raw depth is 0 (np.where(raw == 0, syn, raw));
#   lift      each frame's valid pixels unprojected, voxelized at 3 cm, kNN-20 label smoothing,
#             per-mask size / height / DBSCAN filter, scene points 1-NN within 3 cm;
#   merge     the OR tree with OR >= 0.2 (the build script's "lo2"), over the frames that keep
#             some mask (a frame whose filtered cloud is empty leaves the pairing);
#   vote      dominant group per ScanNet Segmentator superpoint (kThresh 0.05, segMinVerts 20);
#   post      kNN-80 smoothing that ignores unlabelled neighbours and leaves the point out, then
#             instances < 50 points removed (no DBSCAN split at the end).
# With real masks also give the released mask filters and extractor (their groups have to be
# chosen first, so they cannot be set here):
#   segmenter=precomputed segmenter.min_score=0.7 segmenter.border_frac=0.02
#   embed=clip embed.views=topk embed.encoder.model=ViT-L-14-336 embed.encoder.pretrained=openai
#   embed.sam.checkpoint=/weights/sam_vit_h_4b8939.pth
# What stays different from the release is listed in docs/fidelity.md (rows without a switch).
defaults:
  - ovmap_paper
  - override /lift: unproject_released
depth:
  rule: fill_holes
merge:
  rule: ovmap
  threshold: 0.2
  compare: ge
  skip_empty_frames: true
postprocess:
  dbscan_eps: null
  knn_smoothing_k: 80
  knn_rule: released
  min_points: 50
