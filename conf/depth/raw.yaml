# Depth the lift uses: the sensor's raw depth I_d (depth.rule, paper | fill_holes, only matters
# for depth=supplemented).
defaults:
  - /depth_schema@_here_
  - _self_
mode: raw
