# @package _global_
# MaskClustering as released (PKU-EPIC/MaskClustering, its main.py with configs/scannet.json): the
# sensor's raw depth, its back-projection and ball query, view-consensus clustering and
# post-processing; every object scores 1.0. (The release takes every 10th ScanNet frame: with
# dataset=scannet add dataset.frame_stride=10.) Its objects may overlap; the map gives a point in
# several to the smallest; the pipeline's trace keeps them as they are.
# Open-vocabulary features as the release makes them (semantics/get_open-voc_features.py: each
# object's 5 masks of highest coverage, 3 white-padded crops each, CLIP ViT-H-14 /
# laion2b_s32b_b79k, which is embed=clip's default model):
#   embed=clip embed.views=masks  (weights from a local file: embed.encoder.checkpoint=...)
# They cannot be set here: embed is none unless chosen, and options set in this file would land
# in embed=none's node too (a map without features would then name a CLIP model in its config).
defaults:
  - override /pipeline: maskclustering
  - override /depth: raw
  - override /merge: maskclustering
  - override /superpoints: none
eval:
  uniform_scores: true
