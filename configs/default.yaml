# trailmap pipeline configuration. Every value shown is the built-in default (the paper's, or
# CMU's launch value); a config of your own only needs the keys it changes. All sections and
# their remaining keys: src/trailmap/config.py and the stage modules' params.
robot: husky_hdl32e_zed2i        # configs/robots/<name>.yaml: extrinsics, height, footprint

topics: {}                       # role -> topic, e.g. {rgb: /zed2i/zed_node/rgb/image_rect_color}

segmenter:
  backend: trailnet              # trailnet | labels (ground truth topic) | yolo | onnx
  min_confidence: 0.0

semantic_cloud:                  # DESIGN §1 / the paper's semantic point cloud
  min_range: 0.5                 # m from the camera
  max_range: 6.0
  voxel_size: 0.1                # m, voxel centroids with the majority label
  sor_k: 10                      # statistical outlier removal, two-sided
  sor_alpha: 2.0

terrain:                         # CMU terrain analysis (shared/terrain.md)
  preset: cmu_launch             # or cmu_cxx; single keys below override the preset
  cost:
    mode: linear                 # Cg = clip(h / threshold, 0, 1); step: h > threshold
    threshold: 0.1               # m: the paper's "above 0.1 is not traversable"

fusion:
  weight: 0.75                   # w in C = w·Cs + (1 − w)·Cg (the field test's value)

planner:                         # traversability-biased RRT*
  step_m: 2.0
  traversability_weight: 1.0     # W in the edge cost
  cost_form: paper               # paper | per_metre
  reject_far_samples: false      # true = paper-literal: far samples are thrown away
  edge_check: segment            # segment | nodes (paper-literal)
  time_budget_s: 10.0

waypoints:
  spacing_m: 4.0                 # for CMU's FALCO local planner
  send_ahead_m: 4.0              # next waypoint sent while the current one is this far ahead

follower:
  max_speed_mps: 1.0             # Husky A200
  max_yaw_rate_rps: 1.0
