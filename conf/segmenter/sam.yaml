# SAM's automatic mask generator (segment-anything), with the OV-MAP reference code's filters:
# masks scoring < 0.7 dropped, masks with > 70 % of their area in a 2 % image border dropped.
# Needs a local checkpoint (nothing is downloaded), e.g. segmenter.checkpoint=/weights/sam_vit_h_4b8939.pth
defaults:
  - /segmenter_sam_schema@_here_
  - _self_
device: ${device}
# id_order: descending = id 1 the highest score (ours); ascending = id 1 the lowest, as the
# released OV-MAP code numbers CropFormer masks (experiment=ovmap_reference sets it).
