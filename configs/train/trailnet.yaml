# Training of the shipped trailnet model on many worlds (make model). The paper trained
# YOLOv8-seg for 100 epochs at batch 64 on a GPU; trailnet is ~0.5 M parameters and trains on a
# CPU. The data: whole routes of 13 worlds (the standard park and 12 generated ones), every 40th
# frame and more where a structure or a rock is close (dataset_sim_train.yaml), so fewer epochs
# over more varied frames than one world's every 5th frame. Hue / saturation jitter (as
# YOLOv8's hsv_h / hsv_s) stands in for the colours of parks not trained on; the Lovasz term
# works on each class's IoU, so the rare classes count as much as the common ones. After
# training, per-class logit offsets are fitted on the val split (class_bias, on by default).
train:
  epochs: 8
  batch_size: 8
  lr: 0.002
  input_size: [384, 224]
  seed: 0
  rotation_deg: 13.0
  shear_deg: 4.0
  noise_fraction: 0.0018
  hflip: true
  hue: 0.02
  saturation: 0.3
  class_weights: inverse_sqrt
  lovasz_weight: 1.0
  eval_every: 4
