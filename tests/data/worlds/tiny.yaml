# A small world for fast tests: one 30 m trail with a rock on it, a bench and a few trees.
name: tiny
seed: 3
bounds: [-20, 20, -20, 20]
terrain:
  resolution: 0.25
  random_hills: 3
  random_hill_height: [0.3, 0.8]
  random_hill_sigma: [6, 10]
trails:
  - name: main
    points: [[-15, -2], [-5, 0], [5, -1], [15, 3]]
    rough: [[18, 24]]
routes:
  tiny: [main]
hazards:
  - {trail: main, s: 9, kind: rock, size: 0.6}
structures:
  - {trail: main, s: 4, kind: bench, offset: 1.8}
density:
  trees_per_100m2: 2.0
  bushes_per_100m2: 2.0
  rocks_per_100m2: 0.5
