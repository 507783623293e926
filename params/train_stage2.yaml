# Stage 2 of 4D-ROLLS: fine-tune the stage-1 radar model to agree with the LiDAR teacher.
#   rolls train --config params/train_stage2.yaml --out runs/stage2 'data.cache=[cache/train]' \
#       init_from=runs/stage1/last.pt objective_options.teacher=runs/teacher/last.pt
# Loss: w1 L_h1 + w2 L_h2 + w3 L_occ (stage 1, kept) + query_weight KL_q + voxel_weight KL_v,
# KL(p_teacher || p_student) at the occupancy queries and at voxel_samples random voxel
# centres per frame (docs/readme/stage2.md says why both).
objective: stage2
objective_options:
  teacher: runs/teacher/last.pt   # objective: teacher checkpoint, same grid
  query_weight: 1.0
  voxel_weight: 1.0
  voxel_samples: 16384            # ~7 % of the 128 x 128 x 15 voxels per frame and step
init_from: runs/stage1/last.pt    # the stage-1 model it starts from
data:
  cache: [cache/train]
  val_fraction: 0.1
  augment: {mirror_y_prob: 0.5, yaw_max_deg: 5.0, radar_dropout: 0.1}
model:                            # must equal the stage-1 model's sizes (init_from copies by name + shape)
  input_key: radar
  point_channels: [32, 32]
  pool_groups: [3, 4, 4]
  plane_channels: 16
  plane_stride: 1
  backbone_channels: [16, 32, 64]
  tpv_channels: 32
  occ_hidden: [32]
loss: {w1: 1.0, w2: 1.0, w3: 1.0}   # stage-1 terms kept; set a weight to 0 to drop a term
optim: {lr: 1.0e-4, weight_decay: 0.01}   # paper: lr 1e-4 for fine-tuning
batch_size: 2                      # paper
epochs: 1                          # the paper gives none for stage 2
seed: 0
num_workers: 2
device: auto
log_every: 10
