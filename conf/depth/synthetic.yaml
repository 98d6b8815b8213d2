# Depth the lift uses: synthetic depth I_d' splatted from the scene cloud P (depth.rule,
# paper | fill_holes, only matters for depth=supplemented).
defaults:
  - /depth_schema@_here_
  - _self_
mode: synthetic
cache_dir: ${cache_dir}
