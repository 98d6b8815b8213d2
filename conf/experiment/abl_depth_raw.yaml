# @package _global_
# Paper Table III: OV-MAP with raw depth.
defaults:
  - ovmap_paper
  - override /depth: raw
