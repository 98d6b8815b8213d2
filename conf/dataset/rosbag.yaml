# A ROS 1 .bag or ROS 2 bag folder (docs/rosbag.md): each depth image with its nearest colour image
# and the camera pose at its time (tf chain world_frame → camera_frame, or pose_topic).
# Defaults are a RealSense's topics (depth aligned to colour); a TSDF mesh is fused and cached
# in work_dir when no cloud is given.
defaults:
  - /dataset_rosbag_schema@_here_
  - _self_
path: ???
color_topic: /camera/color/image_raw
depth_topic: /camera/aligned_depth_to_color/image_raw
camera_info_topic: /camera/color/camera_info
depth_camera_info_topic: null  # null = colour K (same size) or colour K scaled to depth's size
pose_topic: null  # PoseStamped | PoseWithCovarianceStamped | Odometry | TransformStamped; null = tf
world_frame: map
camera_frame: camera_color_optical_frame  # an optical frame (x right, y down, z forward) ...
camera_axes: optical  # ... or `body` for a ROS body frame (x forward, y left, z up)
tf_topic: /tf
tf_static_topic: /tf_static
sync_tolerance: 0.02  # seconds: depth ↔ nearest colour image
pose_tolerance: null  # seconds: depth ↔ nearest pose sample (interpolated between); null = sync_tolerance
use_header_stamps: true  # false = match by the bag's record time
use_projection_matrix: false  # K from CameraInfo.p (rectified images) instead of .k
depth_scale: 1000.0  # 16UC1 value per metre; 32FC1 is metres
frame_stride: 1
max_frames: null
cloud: null  # a .ply mesh / cloud of the scene; null = TSDF mesh fused from the frames
work_dir: null  # cached mesh, masks2d/ for segmenter=precomputed; null = <bag stem>_ovmap beside it
scene_name: null  # null = the bag's stem
tsdf_voxel: 0.02
tsdf_trunc: 0.08
max_depth: 4.0
