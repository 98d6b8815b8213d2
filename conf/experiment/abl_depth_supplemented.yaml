# @package _global_
# Paper Table III: OV-MAP with supplemented depth.
defaults:
  - ovmap_paper
  - override /depth: supplemented
