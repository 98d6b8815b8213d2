# @package _global_
# OV-MAP as the paper writes it (Kim et al., IROS 2024), and where the paper is silent, as the
# authors' released code does it (teamROBI/OV-MAP) — never this framework's own
# choices, which are in experiment=ovmap_plus. Each line says which of the two it follows;
# docs/fidelity.md has the whole table.
#   paper    supplemented depth by eq. (1) as written (synthetic where raw is 0 OR synthetic is 0),
#            the synthetic depth derived from the scene cloud P (Sec. III-A; how P is rendered
#            the paper does not say, and the release renders a cloud of its own, one pixel per
#            point, which P is too sparse for: P is splatted, depth.source=splat);
#   paper    the lift unprojects each frame's valid pixels with K^-1 and T (Sec. III-A: lift=unproject*);
#   release  ... then its per-frame cleanup: 3 cm voxels, kNN-20 label smoothing, the size /
#            height / DBSCAN mask filter, unlabelled points dropped, scene points 1-NN within
#            3 cm (lift=unproject_released), in its float64 arithmetic (lift.precision); the
#            DBSCAN piece cut per mask (lift.mask_filter.fraction_scope=mask): the release takes the
#            frame's first mask's cut for all, a bug (its variable is never reset), kept only in
#            experiment=ovmap_reference;
#   release  2D mask ids by ascending score (segmenter.id_order), as its get_cropformer;
#   paper    the OR of eq. (2), |a∩b| / max(|a|,|b|), merged when OR > threshold (eq. 3: compare gt);
#   release  threshold 0.2 (the paper gives none; the build script's "lo2"), frames without
#            masks leave the pairing (merge.skip_empty_frames);
#   paper    merged points voxelized at a quarter of the original voxel scale (Sec. III-B:
#            merge.refine_voxel = 3 cm / 4);
#   paper    Felzenszwalb superpoints ("based on [felzenszwalb2004efficient]"), dominant voting (eq. 4);
#   release  ScanNet's Segmentator settings, kThresh 0.05, segMinVerts 20, and its std::sort
#            order of equal-weight edges (superpoints.tie_order=std_sort: the C++ binary's);
#   paper    "nearest neighbor algorithm and DBSCAN" post-processing; how, the release shows:
#            kNN-80 label smoothing (the point and unlabelled neighbours left out), DBSCAN only in
#            the per-frame filter above, instances < 50 points removed;
#   paper    class-agnostic AP with every prediction scored 1.0 (Sec. IV-A).
defaults:
  - override /pipeline: ovmap
  - override /depth: supplemented
  - override /lift: unproject_released
  - override /merge: ovmap
  - override /superpoints: felzenszwalb
  - override /postprocess: default
depth:
  rule: paper
segmenter:
  id_order: ascending
superpoints:
  tie_order: std_sort
merge:
  rule: ovmap
  threshold: 0.2
  compare: gt
  refine_voxel: 0.0075
  skip_empty_frames: true
postprocess:
  dbscan_eps: null
  knn_smoothing_k: 80
  knn_rule: released
  min_points: 50
eval:
  uniform_scores: true
