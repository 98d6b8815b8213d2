# Simulated open-vocabulary features (ovmap.embed.simulated.SimulatedEncoder): CLIP's interface with
# features made from the scene's ground truth, so the semantic table (ScanNet200 AP, head / common /
# tail) can be measured on the synthetic and ScanNet-format benchmarks without CLIP weights. For
# benchmarks and tests only, never a default and never for real data (embed=clip is).
#   text: each class name → a fixed unit vector; names with one head noun (chair / office chair /
#     armchair, table / coffee table, book / books) have cosine `related`.
#   image: a crop's feature = the class vectors of the ground-truth instances under its pixels, weighted
#     by their share of the crop (masked-out pixels add nothing), plus noise on every class's
#     similarity of std sigma = noise * (1 + small * log2+(small_pixels / A) + clutter * (1 - s)), A the
#     dominant object's pixels in the crop, s its share of the crop's annotated pixels.
# The ground truth reaches only this stage (the crops are cut from ground-truth code images, the 2D
# masks from the real frames); no stage that makes the map reads it.
defaults:
  - /embed_clip_schema@_here_
  - _self_
encoder:
  _target_: ovmap.embed.simulated.SimulatedEncoder
  classes: scannet200  # the vocabulary and label ids of the ground truth
  dim: 512
  related: 0.5  # text cosine of two names sharing a head noun
  noise: 0.1  # sigma of a large, clean crop (0 = exact features)
  small: 1.0  # sigma's growth per halving of the object's pixels below small_pixels
  small_pixels: 1024  # 32 x 32
  clutter: 2.0  # sigma's growth with the other objects' share of the crop
  seed: 0
  gt_radius: 0.05  # frames without instance images: a depth pixel takes the nearest GT point's id within it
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
