# Depth the lift uses: synthetic depth I_d' splatted from the scene cloud P (depth.rule,
# paper | fill_holes, only matters for depth=supplemented).
defaults:
  - /depth_schema@_here_
  - _self_
mode: synthetic
cache_dir: ${cache_dir}
# backend: auto | numba | torch: the splat's CPU implementation (auto = numba on the CPU, torch ops on a GPU)
# Where synthetic depth comes from: splat = the scene cloud splatted (render_synthetic_depth);
# release_cloud = the released code's: every cloud_stride-th of the frames the pipeline lifts,
# their raw depth unprojected, cut at WORLD z <= cloud_max_z, cleaned by open3d's statistical
# (20 neighbours, 2 std) and radius (20 points in 5 cm) outlier removals, kept within
# cloud_distance of the scene cloud, drawn one pixel per point (z-buffer, no splat).
# cloud_stride: release_cloud: fuse frames 0, 10, 20, ... of those lifted
# cloud_max_z: release_cloud: world height cut, metres (.inf = none)
# cloud_distance: release_cloud: largest distance to the scene cloud, metres
# round_mm: truncate synthetic depth to whole mm, as the release's uint16 PNG cache does
# cloud_depth_scale (release_cloud): the raw depth images' units per metre (ScanNet 1000) so the
# fused frames' depth is re-read as the release divides its uint16 PNGs; null = as given.
