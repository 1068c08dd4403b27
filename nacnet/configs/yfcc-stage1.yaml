# NACNet, paper setting: YFCC100M / SIFT-2000, stage 1 (noise-free), paper model size.
# Data: OANet's dumped HDF5 files (the OANet dumps the paper uses, Sec. 4.1), found under $NACNET_DATA.
# 541,172 training pairs / 32 per batch = 16,912 steps per epoch; 25 epochs.
# Stage 1 (paper Sec. 3.2, 4.6): GT inliers replaced by their noise-free positions, noise heads muted, loss
# on all three NAC blocks, no noise loss. Adam lr 1e-4, grad-norm clip 0.5.
name: yfcc-stage1
seed: 0
model:
  dim: 512
  num_res_blocks: 6
  num_nac_blocks: 3
  mute_noise: true
loss:
  blocks: all
  noise: false
  beta_in: 10.0  # official code, stage 1: 10 x (mean outlier BCE + mean inlier BCE) (paper Sec. 3.1)
data:
  train:
    sources:
      yfcc:
        type: hdf5
        path: ${NACNET_DATA:-data}/yfcc-sift-2000-train.hdf5
    clean_inliers: true
  val:
    sources:
      yfcc:
        type: hdf5
        path: ${NACNET_DATA:-data}/yfcc-sift-2000-val.hdf5
    batch_size: 32
train:
  steps: 422800
  batch_size: 32
  lr: 1.0e-4
  lr_milestones: []
  grad_clip: 0.5
  val_every: 8456  # twice per epoch
  checkpoint_every: 2000
  log_every: 100
  num_workers: 8
  select_metric: mAP@5
  out_dir: ${NACNET_RUNS:-runs}/yfcc-stage1
