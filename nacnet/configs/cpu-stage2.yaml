# NACNet, CPU config, stage 2 (noisy, denoising): starts from the stage-1 model (weights only).
# Per SPEC: original noisy input, noise heads on, loss on the last NAC block plus the noise loss.
base: cpu-stage1
name: cpu-stage2
model:
  mute_noise: false
loss:
  blocks: last
  noise: true
  beta_in: 1.0  # the paper's weights (beta_out 10, beta_in 1) = the official code's stage 2
data:
  train:
    clean_inliers: false
train:
  steps: 400
  lr: 1.0e-4
  lr_milestones: [320]
  init_from: ${NACNET_RUNS:-runs}/cpu-stage1/best.pt
  out_dir: ${NACNET_RUNS:-runs}/cpu-stage2
