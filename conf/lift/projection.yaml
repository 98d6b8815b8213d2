# Lift 2D masks onto the scene cloud by projecting it into each frame (depth-consistency test).
defaults:
  - /lift_projection_schema@_here_
  - _self_
# backend: auto | numba | torch (auto = numba on the CPU, torch ops on a GPU)
