# Baseline also_r: ALSO-style self-supervised occupancy with radar input (DESIGN.md section 6).
#   rolls train --config params/train_also_r.yaml --out runs/also_r 'data.cache=[cache/train]'
# BCE at the occupancy queries around LiDAR surface points (the same queries as stage 1),
# generic voxel network (rolls_core/model/baselines.py: voxel encoder, BEV U-Net, implicit decoder).
objective: also
objective_options:
  network: {point_channels: [16], bev_channels: 32, backbone_channels: [16, 32, 64],
            feature_channels: 32, decoder_hidden: [32, 32], z_frequencies: 3}
data:
  cache: [cache/train]
  val_fraction: 0.1
  augment: {mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.1}
model: {input_key: radar}           # only input_key and feature_scale are used by the voxel network
optim: {lr: 4.0e-4, weight_decay: 0.01}   # the stage-1 schedule, for a like-for-like comparison
batch_size: 16
epochs: 7
seed: 0
num_workers: 2
device: auto
log_every: 10
