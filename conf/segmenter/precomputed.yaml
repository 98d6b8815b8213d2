# Class-agnostic 2D masks computed elsewhere (e.g. CropFormer, SAM):
# <root>/<scene>/<folder>/<frame stem>.png, a 16-bit label image (0 = no mask, 1..M), plus an
# optional <frame stem>.json {"scores": [...]}; root: null = the scene's folder (scene.meta.root).
defaults:
  - precomputed_schema
  - _self_
root: null
folder: masks2d
min_score: 0.0
