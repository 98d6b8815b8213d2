# Live viewer (ovmap-live viz=rerun): frames, masks, poses and the growing instance cloud logged
# with rerun-sdk (ovmap.live.rerun_log.RerunLogger; entity paths in its module docstring).
#   a file (default): open it afterwards, or while it grows, with `rerun live.rrd`
#   a running viewer: start `rerun`, then viz.connect=rerun+http://127.0.0.1:9876/relay
#   a new viewer:     viz.spawn=true (needs a display); viz.path=null for no file as well
defaults:
  - /viz_rerun_schema@_here_
  - _self_
# path: the .rrd written (its folder must exist; relative = to the working folder); null = none
# connect: URL of a running viewer (rerun+http://host:9876/relay)
# spawn: start a viewer on port 9876 and stream to it
# image_stride: log the images of every n-th frame (poses and trajectory every frame)
# downscale: keep every n-th pixel of the images (intrinsics scaled to match)
# max_points: points of the instance cloud per snapshot (a fixed seeded subset); null = all
# show_unassigned: points without an instance, grey, at world/map/unassigned
# point_radius: metres; negative = UI points
# image_plane_distance: metres from the camera at which the viewer draws the image
# up: the world's up axis: +z (ScanNet, Replica, synthetic) | -y | ...
# max_trajectory: camera centres kept in world/trajectory (older ones thinned)
# flush_timeout: seconds close() waits for a viewer; the file is written regardless
