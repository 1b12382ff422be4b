# Sensor settings of the training data sets `make model` exports: those of dataset_sim.yaml
# (every 40th camera frame) and more frames where a rare class is close: every 6th camera frame
# with a bench or a sign post in view within 10 m, and every 12th with a rock within 6 m.
# Structures (0.2 % of the pixels) and rocks (0.7 %) are the rarest classes, and one frame every
# 2.7 m shows few of them close. The held-out worlds keep dataset_sim.yaml's plain sampling, so
# they are judged on the frames a drive gives.
dataset_every: 40
dataset_near:
  - classes: [structure]
    within_m: 10
    every: 6
  - classes: [rock]
    within_m: 6
    every: 12
