# Class-agnostic 2D masks computed elsewhere (e.g. CropFormer, SAM):
# <root>/<scene>/<folder>/<frame stem>.png, a 16-bit label image (0 = no mask, 1..M), plus an
# optional <frame stem>.json {"scores": [...]}; root: null = the scene's folder (scene.meta.root).
defaults:
  - /segmenter_precomputed_schema@_here_
  - _self_
# The released OV-MAP code drops masks with > 70 % of their pixels in a 2 % image border
# (border_frac: 0.02) and keeps CropFormer masks scoring >= 0.7 (min_score: 0.7); off here.
# id_order: descending = id 1 the highest score (ours); ascending = id 1 the lowest, as the
# released OV-MAP code numbers CropFormer masks (experiment=ovmap_reference sets it).
