# Depth the lift uses: raw depth with holes filled from synthetic depth (paper eq. 1).
# rule: paper      = eq. (1) as written: synthetic where raw is 0 OR synthetic is 0 (so a pixel
#                    the cloud has no point for is 0 even where raw depth exists);
#       fill_holes = the released code, np.where(raw == 0, synthetic, raw): synthetic only where
#                    raw is 0, raw depth kept where the cloud has no point.
# The rule is applied after the synthetic-depth cache, so both rules share cached renders.
defaults:
  - /depth_schema@_here_
  - _self_
mode: supplemented
rule: paper
cache_dir: ${cache_dir}
backend: auto  # auto | numba | torch: the splat's CPU implementation (auto = numba on the CPU, torch ops on a GPU)
