# @package _global_
# Paper Table III: `ovmap experiment=ovmap_paper sweep=depth_ablation`.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      depth: raw,synthetic,supplemented
