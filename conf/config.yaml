# The ovmap main job: map every scene of the dataset, score it, draw it.
# `ovmap` with no arguments runs the default synthetic scene; override any group, e.g.
#   ovmap dataset.preset=tiny segmenter.noise=0
defaults:
  - dataset: synthetic
  - segmenter: simulated
  - depth: supplemented
  - lift: projection
  - merge: ovmap
  - superpoints: felzenszwalb
  - vote: dominant
  - postprocess: default
  - score: default
  - pipeline: ovmap
  - embed: none
  - eval: class_agnostic
  - _self_
  - experiment: null
  - sweep: null
  - optional local: default

seed: 0
device: cpu  # where the pipeline, CLIP and SAM run: cpu | cuda | cuda:<i> | auto (CUDA if available)
# CPU threads the job keeps busy (torch's and numba's pools + the frames read ahead): a number,
# or auto = the cores, divided by hydra.launcher.n_jobs under the joblib launcher (ovmap.utils.threads)
threads: auto
save_maps: true
pictures: true
export_benchmark: false  # <run>/benchmark/<scene>.txt + pred_mask/ (ScanNet format, for ovmap-eval)
export_ply: false  # <run>/ply/<scene>.ply, the mesh coloured by instance (+ an instance property)
benchmark_dir: null  # where export_benchmark writes; null = <run>/benchmark (share it across shards)
force: false  # recompute scenes whose outputs in the run folder are complete
shard: 0  # this job's share of the split: scenes[shard::num_shards]
num_shards: 1
cache_dir: null  # per-scene cache of 2D masks keyed by the segmenter's config (null = off)

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:  # log lines (and warnings) go to stderr; stdout keeps the AP table
    handlers:
      console:
        stream: ext://sys.stderr
      file:  # a full disk stops the log file with one warning, not a traceback per line
        class: ovmap.utils.logs.RunLogFileHandler
