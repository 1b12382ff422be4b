# The recipe of the previous weights: the standard park only (make model-standard). The shipped
# weights (data/samples/models/trailnet.pt) come from make model: configs/train/trailnet.yaml.
# The paper trained YOLOv8-seg for 100 epochs at batch 64 on a GPU; trailnet is ~0.5 M
# parameters and trains on a CPU. class_bias: false keeps that recipe as it was.
train:
  epochs: 12
  batch_size: 8
  lr: 0.002
  input_size: [384, 224]
  seed: 0
  rotation_deg: 13.0
  shear_deg: 4.0
  noise_fraction: 0.0018
  hflip: true
  class_weights: inverse_sqrt
  class_bias: false
