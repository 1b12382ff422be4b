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
  keyframe_distance_m: 0.3       # segment and fuse a frame after 0.3 m or 10 deg of motion
  keyframe_angle_deg: 10.0       # (both 0: every frame)

terrain:                         # CMU terrain analysis (shared/terrain.md)
  preset: cmu_launch             # or cmu_cxx; single keys below override the preset
  cost:
    mode: linear                 # Cg = clip(h / threshold, 0, 1); step: h > threshold
    threshold: 0.1               # m: the paper's "above 0.1 is not traversable"

fusion:
  weight: 0.75                   # w in C = w·Cs + (1 − w)·Cg (the field test's value)

mapping:                         # build-map: association, ICP, global voxel map
  semantic_cost:                 # Cs per class in [0, 1]; the paper does not publish its table
    trail: 0.0
    rough_trail: 0.3
    root: 0.3
    grass: 0.5
    vegetation: 0.9
    rock: 1.0
    tree_trunk: 1.0
    structure: 1.0
    unknown: 0.6                 # class 255 (unlabelled)
  association:
    radius_m: 0.3                # nearest terrain point within this gives Cg; else Cg unknown
    max_pair_dt_s: 0.1           # RGB-D frame <-> terrain cloud nearest in time
    unmatched: drop              # voxels that never got a Cg: drop | fill
  registration:                  # ICP of each keyframe's LiDAR sweep against the registered map
    enabled: true
    estimator: point_to_plane      # point_to_point (the paper's) | point_to_plane | gicp
    matcher: open3d                # open3d (the estimator above) | small_gicp_gicp |
                                   # small_gicp_vgicp | kiss_icp (the bench extra)
    source: scan                   # scan: the de-skewed sweep alone | terrain: the terrain cloud
    voxel_size_m: 0.4              # source and registration-map voxel means
    target_radius_m: 20.0        # global map near the robot used as the target
    max_correspondence_m: 0.5
    max_iterations: 30
    convergence: 1.0e-4          # ICP stops below this relative change of fitness and RMSE
    min_fitness: 0.3             # below: odometry kept
    max_correction_m: 0.5        # ICP step beyond the odometry guess; above: odometry kept
    max_correction_deg: 5.0
    min_improvement: 0.0         # > 0: keep odometry unless ICP lowers the error this much
    keyframe_distance_m: 0.0     # > 0: ICP only after this motion (every sweep is mapped)
    keyframe_angle_deg: 0.0      # both 0: ICP on every sweep
  voxel_size_m: 0.1              # global map voxels (running means of x, y, z, Cs, Cg)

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

sweep:                           # sweep-weights: the paper's Table I study
  weights: [0.0, 0.25, 0.5, 0.75, 1.0]
  runs: 5                        # seeds per weight
  iterations: 6000               # RRT* samples per run (no time limit: repeatable)
