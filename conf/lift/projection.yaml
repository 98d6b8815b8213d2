# Lift 2D masks onto the scene cloud by projecting it into each frame (depth-consistency test).
defaults:
  - /lift_projection_schema@_here_
  - _self_
depth_tolerance: 0.03
alpha: 1.0
beta: 1.0
min_points: 1
backend: auto  # auto | numba | torch (auto = numba on the CPU, torch ops on a GPU)
