# A tiny stage-1 run for tests and CI (seconds on 2 CPU cores): small network, few steps.
#   rolls train --config params/train_stage1_test.yaml --out /tmp/run 'data.cache=[CACHE]'
objective: stage1
data:
  cache: []                  # given by the caller
  val_fraction: 0.25
  augment: null
model:
  point_channels: [8]
  pool_groups: [2, 2, 2]
  plane_channels: 8
  backbone_channels: [8, 16]
  tpv_channels: 8
  occ_hidden: [16]
optim: {lr: 1.0e-2}
batch_size: 2
epochs: 2
num_workers: 0
device: cpu
threads: 1
log_every: 1
progress: false
