# Training of the shipped trailnet model on many worlds (make model). The paper trained
# YOLOv8-seg for 100 epochs at batch 64 on a GPU; trailnet is ~0.5 M parameters and trains on a
# CPU. The data: whole routes of 12 worlds (the standard park and 11 generated ones), every 40th
# frame and every 6th with a structure in view, so fewer epochs over more varied frames than
# one world's every 5th frame. After training, per-class logit offsets are fitted on the val
# split (class_bias, on by default).
train:
  epochs: 10
  batch_size: 8
  lr: 0.002
  input_size: [384, 224]
  seed: 0
  rotation_deg: 13.0
  shear_deg: 4.0
  noise_fraction: 0.0018
  hflip: true
  class_weights: inverse_sqrt
  eval_every: 2
