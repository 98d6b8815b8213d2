# ovmap-live: a stream of posed RGB-D frames in one at a time, an OV-MAP instance map at every
# moment (ovmap.live.mapper.LiveMapper). Same config groups as `ovmap`; e.g.
#   ovmap-live                                     # the synthetic scene over its mesh (prior)
#   ovmap-live experiment=live_no_prior            # the cloud grown from the frames
#   ovmap-live dataset=rosbag dataset.path=run.bag experiment=live_no_prior viz=rerun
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
  - viz: none
  - /live_schema@live
  - _self_
  - experiment: null
  - optional local: default

seed: 0
device: cpu  # cpu | cuda | cuda:<i> | auto
threads: auto  # torch's and numba's CPU threads: a number, or auto = 1 (ovmap.utils.threads)
cache_dir: null  # the depth and segmenter configs read it (null = no caches)

live:
  scene: null  # the dataset's scene to stream; null = its first
  prior: true  # true = lift onto the dataset's cloud/mesh; false = grow the cloud from the frames
  max_frames: null  # stop after this many frames; null = the whole stream
  snapshot_every: 25  # frames between map snapshots (<run>/live/latest.npz); 0 = the final map only
  queries: []  # texts answered at every snapshot (needs embed=clip), e.g. ["a water purifier"]
  top_k: 3  # hits per query
  carry_distance: 0.05  # no prior: GT points farther than this from the grown cloud are "unseen"
  cloud:  # no prior: the cloud grown from the frames (ovmap.ops.voxelmap.VoxelCloud)
    _target_: ovmap.ops.voxelmap.VoxelCloud
    voxel: 0.03  # metres, one point per voxel (2 cm: denser, snapshots twice as slow)
    stride: 2  # every n-th depth row and column is unprojected
    max_depth: 4.0  # metres
    surface_tol: 0.05  # metres: a sample this close to the surface the cloud already shows adds nothing
    device: ${device}
  # no prior: a TSDF fused with the frames beside the cloud (ovmap.ops.tsdf.TSDFMesh); each
  # snapshot is made on its extracted mesh (experiment=live_no_prior sets it). null = the map
  # lives on the grown cloud
  mesh: null
  mesh_carry: null  # metres: a mesh vertex farther from the cloud joins no group; null = 1.5 voxels

hydra:
  run:
    dir: outputs/live/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/live/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    handlers:
      console:
        stream: ext://sys.stderr
