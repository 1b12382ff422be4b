# build-map settings for sparse LiDAR sweeps (a few thousand points a turn: a decimated log such
# as the committed small sample, or a 16-beam sensor far from structure). With the default's
# whole ICP step in x, y and yaw, ICP's noise on such sweeps passes into the trajectory (small
# sample: registered APE 0.068 m against odometry's 0.014 m); weighing the step against a
# 3 cm / 0.3 deg noise keeps it at 0.014 m and halves the map's surface error (median / p95
# 0.6 / 1.6 -> 0.3 / 1.0 cm). build-map's summary gives ICP's median σ per axis: 4-5 mm in
# x / y on such sweeps against 2 mm on a full-rate HDL-32E.
mapping:
  registration:
    icp_sigma_xy_m: 0.03
    icp_sigma_yaw_deg: 0.3
