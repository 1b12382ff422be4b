# Clearpath Husky A200 with a Velodyne HDL-32E and a ZED 2i (the paper's "BrambleBee").
# base_link lies on the ground plane under the robot's centre (x forward, y left, z up).
# Extrinsics: translation in metres, rpy in degrees (fixed axes: roll about x, pitch about y
# (positive = nose down, REP-103), yaw about z). `optical: true` means the child frame is a
# camera optical frame (z forward, x right, y down) of a camera body oriented by rpy.
name: husky_a200_hdl32e_zed2i
base_frame: base_link
length: 0.99
width: 0.67
height: 0.95          # top of the robot (LiDAR) above the ground, m
wheelbase: 0.512
track: 0.555
max_speed: 1.0        # m/s
max_yaw_rate: 1.0     # rad/s
sensors:
  velodyne:
    translation: [0.0, 0.0, 0.75]
    rpy: [0.0, 0.0, 0.0]
  zed2i_left_camera_optical_frame:
    translation: [0.33, 0.06, 0.55]
    rpy: [0.0, 10.0, 0.0]
    optical: true
