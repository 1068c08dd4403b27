# NACNet, paper setting: SUN3D / SIFT-2000, stage 1 (noise-free), paper model size.
# Paper Sec. 4.6 (fine-tuning to SUN3D): 5 noise-free epochs from the YFCC stage-1 model.
# 960,568 training pairs / 32 per batch = 30,018 steps per epoch.
# Stage 1 (paper Sec. 3.2, 4.6): GT inliers replaced by their noise-free positions, noise heads muted, loss
# on all three NAC blocks, no noise loss. Adam lr 1e-4, grad-norm clip 0.5.
name: sun3d-stage1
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
      sun3d:
        type: hdf5
        path: ${NACNET_DATA:-data}/sun3d-sift-2000-train.hdf5
    clean_inliers: true
  val:
    sources:
      sun3d:
        type: hdf5
        path: ${NACNET_DATA:-data}/sun3d-sift-2000-val.hdf5
    batch_size: 32
train:
  steps: 150090
  batch_size: 32
  lr: 1.0e-4
  grad_clip: 0.5
  init_from: ${NACNET_RUNS:-runs}/yfcc-stage1/best.pt
  val_every: 15009  # twice per epoch
  checkpoint_every: 2000
  log_every: 100
  num_workers: 8
  select_metric: mAP@5
  out_dir: ${NACNET_RUNS:-runs}/sun3d-stage1
