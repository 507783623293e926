# Baseline uno_l: UnO-style occupancy field with lidar input (DESIGN.md section 6).
#   rolls train --config params/train_uno_l.yaml --out runs/uno_l 'data.cache=[cache/train]'
# BCE at samples along the LiDAR rays (rolls_core/labels/rays.py): free in [min_range, d - free_margin),
# occupied in (d, d + occupied_depth]; drawn afresh every step. Same voxel network as ALSO.
objective: uno
objective_options:
  network: {point_channels: [16], bev_channels: 32, backbone_channels: [16, 32, 64],
            feature_channels: 32, decoder_hidden: [32, 32], z_frequencies: 3}
  rays: {num_samples: 8192, occupied_fraction: 0.5, occupied_depth: 0.3, free_margin: 0.1, min_range: 0.5}
data:
  cache: [cache/train]
  val_fraction: 0.1
  augment: {mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.0}
model: {input_key: lidar}
optim: {lr: 4.0e-4, weight_decay: 0.01}
batch_size: 16
epochs: 7
seed: 0
num_workers: 2
device: auto
log_every: 10
