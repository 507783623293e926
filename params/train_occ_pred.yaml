# Semantic occupancy prediction head on a pre-trained 4D-ROLLS model (paper section III.D).
#   rolls labels --bag SIMULATED_BAG [--bag ...] --out cache/train      (ground truth: /eval/occupancy_gt)
#   rolls train --config params/train_occ_pred.yaml --out runs/occ_pred 'data.cache=[cache/train]' \
#       init_from=runs/stage1/last.pt            (or a stage-2 checkpoint)
# Head: per BEV pixel, an MLP scores each z layer's occupancy feature, softmax over z, weighted
# sum -> BEV feature map -> U-Net -> Z x 7 channels per pixel, plus a per-voxel linear classifier of
# the voxel feature -> 7 classes per voxel (0 free, 1..6 as bev_seg); docs/readme/downstream.md.
# Loss: cross-entropy against the cache's occ_gt, 255 (occupied, unlabeled) ignored.
objective: occ_pred
objective_options:
  freeze_backbone: true      # head only: the model's occupancy output stays the init_from model's
  class_weights: [1, 3, 6, 6, 10, 8, 10]   # ~ inverse sqrt of the simulated voxel class frequencies, capped at 10
  stage1_weight: 0.0         # > 0 (with freeze_backbone: false) keeps the stage-1 loss while fine-tuning
  head:
    num_classes: 7
    score_hidden: [8]        # the z-scoring MLP: H -> 8 -> 1 per voxel (+ a learned per-layer bias)
    unet_channels: [16, 32, 64]
    bev_stride: 1            # offline task: full resolution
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
