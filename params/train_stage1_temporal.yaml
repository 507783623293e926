# Multi-scan fine-tune of a stage-1 model: the input is the last K radar scans (K drawn in
# 1..k_max per item, so the model also works from a bag's first scan), brought into the current
# scan's frame by odometry (or, for odom_dropout of the items, by the Doppler ego-velocity), each
# point carrying its age as a 6th feature. init_from widens the single-scan model's first point
# layer with a zero age column, so the fine-tune starts exactly at the single-scan model.
# Needs a cache of this rolls version (frames carry their odometry: `rolls labels`).
#   rolls labels --bag BAG [--bag ...] --out cache/train
#   rolls train --config params/train_stage1_temporal.yaml --out runs/stage1_temporal \
#       init_from=runs/stage1_rays/last.pt [key.path=value ...]
objective: stage1
data:
  cache: [cache/train]
  val_cache: []
  val_fraction: 0.1
  augment:                   # as params/train_stage1_rays.yaml, plus the sensor randomisations
    mirror_y_prob: 0.5
    yaw_max_deg: 5.0
    radar_dropout: 0.1
    keep_min: 0.05           # kept radar fraction log-uniform in [0.05, 1] (a sparse sensor)
    power_offset_db: 6.0
    elevation_noise_deg: 3.0
  resample_queries: true
  temporal:                  # rolls_core.data.temporal.TemporalConfig
    k_max: 5                 # K in 1..5 per training item
    val_k: null              # validation K (null: k_max)
    odom_dropout: 0.3        # items built without odometry (Doppler ego-velocity, constant velocity)
    max_age_s: 0.5           # oldest scan kept
    moving_threshold: 0.5    # m/s: older scans' moving points are left out
model:                       # the stage-1 sizes (init_from must match), plus the age input
  input_key: radar
  point_channels: [32, 32]
  pool_groups: [3, 4, 4]
  plane_channels: 16
  plane_stride: 1
  backbone_channels: [16, 32, 64]
  tpv_channels: 32
  occ_hidden: [32]
  age_feature: true
loss:
  supervision: rays
  w_rays: 1.0
optim:
  lr: 2.0e-4
  weight_decay: 0.01
schedule:
  name: cosine
  warmup_steps: 30
  min_lr_ratio: 0.05
batch_size: 16
epochs: 1                    # the cosine spans epochs x (frames / batch): set epochs so that is about 600
max_steps: 600               # ... and this stops the run there
init_from: null              # the stage-1 checkpoint (required in practice)
seed: 0
num_workers: 2
device: auto
log_every: 10
