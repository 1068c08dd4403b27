# NACNet, paper setting: YFCC100M / SIFT-2000, stage 2 (noisy input, denoising), from stage 1.
# 10 epochs of 16,912 steps; lr x0.1 after epoch 8. Loss on the last NAC block plus the noise
# loss (a_ns = 100). Starts from the stage-1 model (weights only, fresh optimizer).
base: yfcc-stage1
name: yfcc-stage2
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
  steps: 169120
  lr_milestones: [135296]
  lr_gamma: 0.1
  init_from: ${NACNET_RUNS:-runs}/yfcc-stage1/best.pt
  out_dir: ${NACNET_RUNS:-runs}/yfcc-stage2
