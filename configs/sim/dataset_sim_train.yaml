# Sensor settings of the training data sets `make model` exports: those of dataset_sim.yaml
# (every 40th camera frame) and, where a bench or a sign post is in view within 10 m, every
# 6th camera frame as well. Structures are the rarest class (0.2 % of the pixels) and a frame
# every 2.7 m shows few of them close (every 15th and 8 epochs: structure IoU 46.7 % on the
# held-out worlds; every 6th and 10 epochs: 63.6 %); the held-out worlds keep dataset_sim.yaml's
# plain sampling, so they are judged on the frames a drive gives.
dataset_every: 40
dataset_near:
  classes: [structure]
  within_m: 10
  every: 6
