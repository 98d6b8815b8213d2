# @package _global_
# OR-threshold sweep of OV-MAP's merge: `ovmap experiment=ovmap_paper sweep=merge_threshold`.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      merge.threshold: 0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9
