# Lift 2D masks onto the scene cloud by projecting it into each frame (depth-consistency test).
defaults:
  - projection_schema
  - _self_
depth_tolerance: 0.03
alpha: 1.0
beta: 1.0
min_points: 1
