# Depth the lift uses: the sensor's raw depth I_d.
defaults:
  - depth_schema
  - _self_
mode: raw
cache_dir: null
