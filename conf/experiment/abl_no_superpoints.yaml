# @package _global_
# OV-MAP without mesh superpoints: every point takes its own dominant group.
defaults:
  - ovmap_paper
  - override /superpoints: none
