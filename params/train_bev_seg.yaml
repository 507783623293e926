# BEV semantic segmentation head on a pre-trained 4D-ROLLS model (paper section III.D).
#   rolls labels --bag SIMULATED_BAG [--bag ...] --out cache/train      (ground truth: /eval/occupancy_gt)
#   rolls train --config params/train_bev_seg.yaml --out runs/bev_seg 'data.cache=[cache/train]' \
#       init_from=runs/stage1/last.pt            (or a stage-2 checkpoint)
# Head: per BEV pixel, an MLP scores each z layer's occupancy feature, softmax over z, weighted
# sum -> BEV feature map -> U-Net -> 7 classes (0 empty column, 1 ground, 2 building/wall,
# 3 vehicle, 4 pedestrian, 5 vegetation, 6 pole); docs/readme/downstream.md.
# Loss: cross-entropy against the cache's bev_labels, 255 (occupied, unlabeled) ignored.
objective: bev_seg
objective_options:
  freeze_backbone: true      # head only: the model's occupancy output stays the init_from model's
  class_weights: [1, 1, 4, 3, 10, 3, 10]   # ~ inverse sqrt of the simulated class frequencies, capped at 10
  stage1_weight: 0.0         # > 0 (with freeze_backbone: false) keeps the stage-1 loss while fine-tuning
  head:                      # sized for the live node's budget (+<= 10 ms p50); docs/readme/downstream.md
    num_classes: 7
    score_hidden: []         # the z-scoring MLP: one linear layer H -> 1 per voxel (+ a learned per-layer bias)
    unet_channels: [8, 16, 32]
    bev_stride: 2            # pool every 2nd column in x and y, U-Net at 64 x 64, repeat over 2 x 2 cells
    feature_norm: false      # true: a BatchNorm on the occupancy features; measured worse for pre-trained (make transfer)
init_from: runs/stage1/last.pt
data:
  cache: [cache/train]
  val_fraction: 0.1
  augment: {mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.1}
model:                       # must equal the init_from model's sizes (weights are copied by name + shape)
  input_key: radar
  point_channels: [32, 32]
  pool_groups: [3, 4, 4]
  plane_channels: 16
  plane_stride: 1
  backbone_channels: [16, 32, 64]
  tpv_channels: 32
  occ_hidden: [32]
optim: {lr: 1.0e-3, weight_decay: 0.01}   # the paper gives no downstream settings; ours
batch_size: 4
epochs: 4
seed: 0
num_workers: 2
device: auto
log_every: 10
