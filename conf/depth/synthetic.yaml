# Depth the lift uses: synthetic depth I_d' splatted from the scene cloud P (depth.rule,
# paper | fill_holes, only matters for depth=supplemented).
defaults:
  - /depth_schema@_here_
  - _self_
mode: synthetic
cache_dir: ${cache_dir}
backend: auto  # auto | numba | torch: the splat's CPU implementation (auto = numba on the CPU, torch ops on a GPU)
