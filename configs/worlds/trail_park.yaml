# The default simulated hiking-trail park: two routes from one trailhead.
#   path1: trailhead -> east loop with a hairpin (grass shortcut across it), a rock and a
#          fallen trunk on the trail, a bench.
#   path2: trailhead -> north ridge with a switchback up a hill, rough stretches, a fallen trunk.
# Units: metres. Arc lengths (s) count from each trail's own start.
name: trail_park
seed: 7
bounds: [-50, 50, -50, 50]
terrain:
  resolution: 0.25
  hills:
    - {x: -33, y: 2, height: 5.0, sigma: 12}
    - {x: 14, y: 30, height: 2.5, sigma: 14}
  random_hills: 8
  random_hill_height: [0.4, 1.6]
  random_hill_sigma: [7, 18]
  max_slope_deg: 15
trails:
  - name: trailhead
    points: [[-44, -40], [-36, -38.5], [-28, -35], [-22, -30]]
    width: [1.1, 1.4]
  - name: loop
    points: [[-22, -30], [-12, -31], [0, -28], [10, -22], [19, -13], [28, -7], [35, 1],
             [35, 9], [29, 12], [23, 9], [21, 17], [24, 27], [31, 35], [42, 41]]
    width: [1.0, 1.5]
    rough: [[20, 32], [96, 108]]
  - name: ridge
    points: [[-22, -30], [-28, -22], [-21, -14], [-35, -8], [-23, 0], [-38, 6], [-27, 15],
             [-19, 24], [-7, 31], [6, 38], [18, 44]]
    width: [1.0, 1.4]
    rough: [[40, 55], [120, 132]]
routes:
  path1: [trailhead, loop]
  path2: [trailhead, ridge]
hazards:
  - {trail: trailhead, s: 14, kind: rock, size: 0.55}
  - {trail: loop, s: 48, kind: log, size: 0.45}
  - {trail: loop, s: 118, kind: rock, size: 0.7}
  - {trail: ridge, s: 88, kind: log, size: 0.4}
structures:
  - {trail: trailhead, s: 6, kind: bench, offset: 1.7}
  - {trail: trailhead, s: 22, kind: sign, offset: -1.3}
clearings:
  # the grass inside the loop's hairpin: a safe shortcut from (19, -13) to (23, 9)
  - {x: 23, y: -3, radius: 9}
density:
  trees_per_100m2: 1.6
  bushes_per_100m2: 2.5
  rocks_per_100m2: 0.6
  roots_per_10m: 1.4
