# The LiDAR teacher of stage 2: the 4D-ROLLS network and stage-1 losses on LiDAR input alone.
#   rolls train --config params/train_teacher.yaml --out runs/teacher 'data.cache=[cache/train]'
# Radar is not read: the height terms average over the cells the LiDAR input covers
# (height_valid), the occupancy BCE is on the same LiDAR queries as stage 1.
objective: teacher
data:
  cache: [cache/train]
  val_fraction: 0.1
  augment: {mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.0}   # radar dropout is moot here
model:
  input_key: lidar           # the teacher's only difference from stage 1
  point_channels: [32, 32]
  pool_groups: [3, 4, 4]
  plane_channels: 16
  plane_stride: 1
  backbone_channels: [16, 32, 64]
  tpv_channels: 32
  occ_hidden: [32]
loss: {w1: 1.0, w2: 1.0, w3: 1.0}
optim: {lr: 4.0e-4, weight_decay: 0.01}   # as stage 1 (paper)
batch_size: 16
epochs: 7
seed: 0
num_workers: 2
device: auto
log_every: 10
