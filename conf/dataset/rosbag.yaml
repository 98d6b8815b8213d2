# A ROS 1 .bag or ROS 2 bag folder (docs/rosbag.md): each depth image with its nearest colour image
# and the camera pose at its time (tf chain world_frame → camera_frame, or pose_topic).
# Defaults are a RealSense's topics (depth aligned to colour); a TSDF mesh is fused and cached
# in work_dir when no cloud is given.
defaults:
  - /dataset_rosbag_schema@_here_
  - _self_
# depth_camera_info_topic: null = colour K (same size) or colour K scaled to depth's size
# pose_topic: PoseStamped | PoseWithCovarianceStamped | Odometry | TransformStamped; null = tf
# camera_frame: an optical frame (x right, y down, z forward) ...
# camera_axes: ... or `body` for a ROS body frame (x forward, y left, z up)
# sync_tolerance: seconds: depth ↔ nearest colour image
# pose_tolerance: seconds: depth ↔ nearest pose sample (interpolated between); null = sync_tolerance
# use_header_stamps: false = match by the bag's record time
# use_projection_matrix: K from CameraInfo.p (rectified images) instead of .k
# depth_scale: 16UC1 value per metre; 32FC1 is metres
# cloud: a .ply mesh / cloud of the scene; null = TSDF mesh fused from the frames
# work_dir: cached mesh, masks2d/ for segmenter=precomputed; null = <bag stem>_ovmap beside it
# scene_name: null = the bag's stem
