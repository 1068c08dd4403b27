# NACNet, paper setting: SUN3D / SIFT-2000, stage 2 (noisy input, denoising): 10 epochs of
# 30,018 steps from the SUN3D stage-1 model, lr x0.1 after epoch 8.
base: sun3d-stage1
name: sun3d-stage2
model:
  mute_noise: false
loss:
  blocks: last
  noise: true
  beta_in: 1.0  # paper: beta_out 10, beta_in 1 (= the official code's stage 2)
data:
  train:
    clean_inliers: false
train:
  steps: 300180
  lr_milestones: [240144]
  lr_gamma: 0.1
  init_from: ${NACNET_RUNS:-runs}/sun3d-stage1/best.pt
  out_dir: ${NACNET_RUNS:-runs}/sun3d-stage2
