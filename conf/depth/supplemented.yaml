# Depth the lift uses: raw depth with holes filled from synthetic depth (paper eq. 1).
defaults:
  - depth_schema
  - _self_
mode: supplemented
cache_dir: ${cache_dir}
