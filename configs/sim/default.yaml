# Full sensor models: Velodyne HDL-32E (32 rings, +10.67..-30.67 deg, 0.16 deg azimuth steps,
# 10 Hz, 1-100 m, 2 cm noise) and ZED 2i left camera (640x360 at 15 Hz, bgra8 + 32FC1 depth),
# LIO-SAM-style odometry at 10 Hz with slow drift. These are also the built-in defaults.
lidar:
  topic: /velodyne_points
  frame_id: velodyne
  rate_hz: 10
  rings: 32
  min_elevation_deg: -30.67
  max_elevation_deg: 10.67
  azimuth_step_deg: 0.16
  min_range: 1.0
  max_range: 100.0
  range_noise: 0.02
camera:
  namespace: /zed2i/zed_node
  frame_id: zed2i_left_camera_optical_frame
  rate_hz: 15
  width: 640
  height: 360
  hfov_deg: 100
  min_depth: 0.3
  max_depth: 20.0
  depth_noise: 0.002
  labels_topic: /zed2i/zed_node/semantic/labels
odometry:
  topic: /lio_sam/mapping/odometry
  frame_id: odom
  child_frame_id: odom_mapping
  rate_hz: 10
  drift_xy: 0.003
  drift_z: 0.002
  drift_yaw: 0.0005
drive:
  speed: 1.0
  wander: 0.12
dataset_every: 5
