# Per-instance CLIP features from each instance's best view (paper: ViT-H-14, score α·pixels +
# β·points). The released code's extractor: views=topk top_k=5 levels=3 with ViT-L-14-336/openai.
# Weights are read from a local checkpoint or the local cache only; nothing is downloaded.
defaults:
  - clip_schema
  - _self_
encoder:
  _target_: ovmap.embed.clip.load_open_clip
  model: ViT-H-14
  pretrained: laion2b_s32b_b79k
  checkpoint: null  # a local weights file; takes precedence over the cache
  cache_dir: null  # a Hugging Face hub cache already holding the weights
  device: ${device}
views: best
top_k: 5
levels: 1
expand: 0.1
batch_size: 64
min_points: 5
depth_tol: 0.25
preprocess_workers: 0  # threads preprocessing crops while the model encodes (4-8 with a GPU)
