# CropFormer-like class-agnostic masks simulated from synthetic instance images.
# noise=0 gives perfect masks; noise scales every corruption.
defaults:
  - /segmenter_simulated_schema@_here_
  - _self_
noise: 1.0
seed: ${seed}
