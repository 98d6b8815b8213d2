# CropFormer-like class-agnostic masks simulated from synthetic instance images.
# noise=0 gives perfect masks; noise scales every corruption.
# errors: consistent (the default) = each object's granularity (whole / split into its parts / merged with a
#   touching neighbour or its support) drawn once per scene and held across nearby views,
#   misses by image size, scores tied to mask IoU. Its rates (split_prob, merge_*_prob,
#   flip_*, view_scale_*, miss_*, score_*) are constructor parameters of SimulatedSegmenter,
#   settable here or as segmenter.<name>=...; the table is in docs/simulated-masks.md.
#   iid = merges, splits and misses drawn afresh in every frame.
# spurious_rate, boundary_prob, boundary_px_max: null = the error model's own (iid 1.0 / 0.5 / 3;
#   consistent 2.0 / 0.75 / 4, calibrated on published figures: experiments/README.md).
defaults:
  - /segmenter_simulated_schema@_here_
  - _self_
seed: ${seed}
errors: consistent
# id_order: descending = id 1 the highest score (ours); ascending = id 1 the lowest, as the
# released OV-MAP code numbers CropFormer masks (experiment=ovmap_reference sets it).
