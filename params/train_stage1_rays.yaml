# Stage 1 with dense ray supervision: the paper's stage 1 (params/train_stage1.yaml) plus a BCE
# term at voxels the LiDAR observed (free along every ray, occupied at the returns), sampled
# afresh every step with a bias to surfaces and importance-weighted so that the probabilities
# stay calibrated; the occupancy queries are redrawn every visit too. Needs a cache with
# ray_labels (any `rolls labels` of this version).
#   rolls labels --bag BAG [--bag ...] --out cache/train
#   rolls train --config params/train_stage1_rays.yaml --out runs/stage1_rays [key.path=value ...]
# Paper defaults (section IV.A): AdamW, weight decay 0.01, lr 4e-4, batch 16, 7 epochs.
# Every key is optional; the values below are the defaults unless marked "paper".
objective: stage1            # rolls_core.train.OBJECTIVES
data:
  cache: [cache/train]       # `rolls labels --out` directories (override: 'data.cache=[a,b]')
  val_cache: []              # held-out caches; empty: hold out whole bags (or a single bag's tail)
  val_fraction: 0.1          # ... this share of each cache's bags / frames
  augment:                   # training split only; `augment: null` turns it off
    mirror_y_prob: 0.5       # mirror in y (grid must be symmetric in y)
    yaw_max_deg: 5.0         # yaw about the LiDAR origin, U(-a, a)
    radar_dropout: 0.1       # drop each radar point with this probability
  resample_queries: true    # fresh occupancy queries from the cached LiDAR every visit
model:                       # rolls_core.model.ModelConfig (sizes are ours; the paper gives none)
  input_key: radar           # radar (stage 1/2) or lidar (teacher)
  point_channels: [32, 32]
  pool_groups: [3, 4, 4]
  plane_channels: 16
  plane_stride: 1
  backbone_channels: [16, 32, 64]
  tpv_channels: 32
  occ_hidden: [32]
loss:
  w1: 1.0                    # L = w1 L_height^1 + w2 L_height^2 + w3 L_occ + w_rays L_rays
  w2: 1.0
  w3: 1.0
  supervision: rays          # paper | rays
  w_rays: 1.0
  rays:                      # rolls_core.model.ray_loss.RayLossConfig
    samples: 8192            # per frame and step
    occupied_share: 0.3      # of the samples: voxels holding returns
    near_free_share: 0.3     # free voxels next to an occupied one; far free gets the rest
optim:
  lr: 4.0e-4                 # paper
  weight_decay: 0.01         # paper
  betas: [0.9, 0.999]
  grad_clip: 0.0             # max global grad norm; 0 = off
schedule:
  name: none                 # none | cosine | onecycle (the paper names none)
  warmup_steps: 0
  min_lr_ratio: 0.0
batch_size: 16               # paper; global, split over torchrun processes
epochs: 7                    # paper
max_steps: 0                 # 0 = no limit
init_from: null
seed: 0
num_workers: 2
device: auto                 # auto | cpu | cuda
threads: 0                   # torch threads per process; 0 = torch default
log_every: 10
