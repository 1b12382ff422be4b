# Sensor settings of the segmentation data sets `make model` exports (trailmap simulate
# --sim-config): the standard sensors, every 40th camera frame (0.375 Hz at 15 Hz, about one
# frame per 2.7 m driven), so whole routes of many worlds give a data set that trains on a CPU.
dataset_every: 40
