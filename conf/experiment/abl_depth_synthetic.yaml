# @package _global_
# Paper Table III: OV-MAP with synthetic depth.
defaults:
  - ovmap_paper
  - override /depth: synthetic
