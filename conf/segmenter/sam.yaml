# SAM's automatic mask generator (segment-anything), with the OV-MAP reference code's filters:
# masks scoring < 0.7 dropped, masks with > 70 % of their area in a 2 % image border dropped.
# Needs a local checkpoint (nothing is downloaded), e.g. segmenter.checkpoint=/weights/sam_vit_h_4b8939.pth
defaults:
  - /segmenter_sam_schema@_here_
  - _self_
model_type: vit_h
checkpoint: null
points_per_side: 32
points_per_batch: 64
pred_iou_thresh: 0.88
stability_score_thresh: 0.95
min_score: 0.7
border_frac: 0.02
max_border_ratio: 0.7
device: ${device}
random_weights: false
# id_order: descending = id 1 the highest score (ours); ascending = id 1 the lowest, as the
# released OV-MAP code numbers CropFormer masks (experiment=ovmap_reference sets it).
id_order: descending
