# A sparser sensor set for the small committed sample (data/samples/small/): all 32 HDL-32E
# rings at 10 Hz but a 3.0 deg azimuth step (120 columns instead of 2250), and the ZED 2i at
# 320x180, 4 Hz, with depth in OpenNI mode (16UC1 millimetres). Everything else as
# configs/sim/default.yaml.
lidar:
  azimuth_step_deg: 3.0
camera:
  width: 320
  height: 180
  rate_hz: 4
  depth_encoding: 16UC1
