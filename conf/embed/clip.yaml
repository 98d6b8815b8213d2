# Per-instance CLIP features (ovmap.embed). Three view policies:
#   views=best (default, the paper, Sec. III-C): each instance's best view (score α·pixels + β·points),
#     one crop of its best 2D mask (crop=mask_box); the paper uses ViT-H-14.
#   views=topk: the released code's extractor (OpenMask3D's FeaturesExtractor): the top-5 frames by
#     distinct visible depth pixels, SAM re-masking, 3 crop levels, mean of the crops' features.
#     The release runs it with ViT-L/14@336px and SAM ViT-H:
#       embed.views=topk embed.encoder.model=ViT-L-14-336 embed.encoder.pretrained=openai
#       embed.sam.checkpoint=/weights/sam_vit_h_4b8939.pth
#   views=masks: MaskClustering's (semantics/get_open-voc_features.py), for maps of
#     experiment=baseline_maskclustering: each object's 5 representative 2D masks, 3 crops each
#     padded to white squares, the mean over masks of the mean crop feature; ViT-H-14 as here.
# Weights are read from local checkpoints or the local cache only; nothing is downloaded.
defaults:
  - /embed_clip_schema@_here_
  - _self_
encoder:
  _target_: ovmap.embed.clip.load_open_clip
  model: ViT-H-14  # the paper's; the release: ViT-L-14-336 (pretrained: openai)
  pretrained: laion2b_s32b_b79k
  checkpoint: null  # a local weights file; takes precedence over the cache
  cache_dir: null  # a Hugging Face hub cache already holding the weights
  device: ${device}
# views: best (the paper) | topk (the released code / OpenMask3D) | masks (MaskClustering's)
# views=best only: mask_box = box of the best 2D mask (the paper's "crops corresponding to the g mask
# area") | mask_box_masked = that box, pixels outside the mask black | points = box of the visible
# projected points (ovmap's rule before best_label). best_label -1 → the points' box.
# top_k: views=topk: views per instance (OpenMask3D: 5)
# levels: crops per view, each expanded by int(side·expand)·level; null = best 1 (paper), topk and masks 3
# expand: OpenMask3D's multi_level_expansion_ratio (MaskClustering's too)
# batch_size: crops per CLIP forward pass
# min_points: views=best, points' box: visible points it needs (ovmap's)
# depth_tolerance: views=best, points' box: one-sided occlusion tolerance, metres (ovmap's)
# views=topk: |sensor depth − point depth| <= vis_threshold (two-sided, invalid depth = not visible).
# vis_threshold: the OV-MAP release's config; OpenMask3D's own config: 0.2
# views=topk: SAM masks from the visible pixels (OpenMask3D's run_sam); checkpoint null = no SAM:
# the box of the visible pixels is cropped (ovmap's fallback, not the release's behaviour).
sam:
  _target_: ovmap.embed.remask.load_point_masker
  checkpoint: null  # the release: sam_vit_h_4b8939.pth (local file)
  model_type: vit_h  # the release's
  rounds: 10  # OpenMask3D's num_random_rounds
  points: 5  # OpenMask3D's num_selected_points
  seed: 0  # seeds each view's draws (the release: numpy's unseeded global generator)
  device: ${device}
  random_weights: false  # tests only
# frame_batch: views=topk: frames projected together (and how long a view waits to be cut)
# preprocess_workers: threads preprocessing crops while the model encodes (4-8 with a GPU)
