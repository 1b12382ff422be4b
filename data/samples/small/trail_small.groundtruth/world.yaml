name: trail_park
seed: 7
bounds:
- -50.0
- 50.0
- -50.0
- 50.0
terrain:
  resolution: 0.25
  hills:
  - x: -33.0
    y: 2.0
    height: 5.0
    sigma: 12.0
  - x: 14.0
    y: 30.0
    height: 2.5
    sigma: 14.0
  random_hills: 8
  random_hill_height:
  - 0.4
  - 1.6
  random_hill_sigma:
  - 7.0
  - 18.0
  max_slope_deg: 15.0
  grass_roughness: 0.01
  rough_trail_roughness: 0.03
  trail_depression: 0.03
trails:
- name: trailhead
  points:
  - - -44.0
    - -40.0
  - - -36.0
    - -38.5
  - - -28.0
    - -35.0
  - - -22.0
    - -30.0
  width:
  - 1.1
  - 1.4
  rough: []
- name: loop
  points:
  - - -22.0
    - -30.0
  - - -12.0
    - -31.0
  - - 0.0
    - -28.0
  - - 10.0
    - -22.0
  - - 19.0
    - -13.0
  - - 28.0
    - -7.0
  - - 35.0
    - 1.0
  - - 35.0
    - 9.0
  - - 29.0
    - 12.0
  - - 23.0
    - 9.0
  - - 21.0
    - 17.0
  - - 24.0
    - 27.0
  - - 31.0
    - 35.0
  - - 42.0
    - 41.0
  width:
  - 1.0
  - 1.5
  rough:
  - - 20.0
    - 32.0
  - - 96.0
    - 108.0
- name: ridge
  points:
  - - -22.0
    - -30.0
  - - -28.0
    - -22.0
  - - -21.0
    - -14.0
  - - -35.0
    - -8.0
  - - -23.0
    - 0.0
  - - -38.0
    - 6.0
  - - -27.0
    - 15.0
  - - -19.0
    - 24.0
  - - -7.0
    - 31.0
  - - 6.0
    - 38.0
  - - 18.0
    - 44.0
  width:
  - 1.0
  - 1.4
  rough:
  - - 40.0
    - 55.0
  - - 120.0
    - 132.0
routes:
  path1:
  - trailhead
  - loop
  path2:
  - trailhead
  - ridge
hazards:
- trail: trailhead
  s: 14.0
  kind: rock
  size: 0.55
- trail: loop
  s: 48.0
  kind: log
  size: 0.45
- trail: loop
  s: 118.0
  kind: rock
  size: 0.7
- trail: ridge
  s: 88.0
  kind: log
  size: 0.4
structures:
- trail: trailhead
  s: 6.0
  kind: bench
  offset: 1.7
- trail: trailhead
  s: 22.0
  kind: sign
  offset: -1.3
clearings:
- x: 23.0
  y: -3.0
  radius: 9.0
density:
  trees_per_100m2: 1.6
  bushes_per_100m2: 2.5
  rocks_per_100m2: 0.6
  roots_per_10m: 1.4
  leaning_tree_fraction: 0.2
raster_resolution: 0.1
