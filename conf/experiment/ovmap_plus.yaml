# @package _global_
# OV-MAP plus this framework's own choices beyond the paper and the release,
# each one a row of docs/fidelity.md marked "ovmap_plus", on top of experiment=ovmap_paper:
#   - the projection lift: P projected into each frame, a point joins the mask under its pixel
#     when its depth agrees within 3 cm (lift=projection), in place of the paper's unprojection
#     with the release's per-frame cleanup; and its post-processing: disconnected instances split
#     by DBSCAN (postprocess.dbscan_eps=0.1), no kNN-80 smoothing; the tree over every frame
#     (merge.skip_empty_frames=false), no quarter-voxel refinement, ids by descending score,
#     equal-weight superpoint edges in stable order;
#     (the choices of the framework's default config; their measured effect against the paper's:
#     experiments/README.md, "Issue 27");
#   - instances ranked by their support across views, discounted for what is left of a merged
#     group after voting (score.method=support_retention: sqrt(views) x vote agreement x
#     sqrt(retention)) instead of 1.0 each;
#   - semantic predictions ranked by that score times their class's CLIP similarity
#     (eval.semantic_score=product);
#   - frames' groups merged at OR > 0.1 (with view-consistent mask errors most lost
#     instances are split at the merge; 0.1 gains on held-out scenes with both error models).
# experiments/scores.py has the table against the paper (and what else was tried).
defaults:
  - ovmap_paper
  - override /lift: projection
  - _self_
segmenter:
  id_order: descending
superpoints:
  tie_order: stable
merge:
  threshold: 0.1
  refine_voxel: null
  skip_empty_frames: false
postprocess:
  dbscan_eps: 0.1
  knn_smoothing_k: 0
  knn_rule: majority
eval:
  uniform_scores: false
  semantic_score: product
score:
  method: support_retention
