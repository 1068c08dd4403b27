# NACNet, CPU config, stage 2 (noisy, denoising): starts from the stage-1 model (weights only).
# Paper Sec. 3.2, 4.6: original noisy input, noise heads on, loss on the last NAC block plus the noise loss.
base: cpu-stage1
name: cpu-stage2
model:
  mute_noise: false
loss:
  blocks: last
  noise: true
  beta_in: 10.0  # balanced as in stage 1. The paper's 10:1 (beta_in 1) was tried for this small,
  # briefly trained model and made it too conservative: held-out inlier recall 0.41, synthetic
  # validation F1 0.03 and mAP@5 0, vs 0.93 / 0.82 / 15.6 % balanced (nacnet/weights/nacnet-cpu-v1.md)
data:
  train:
    clean_inliers: false
train:
  steps: 400
  lr: 1.0e-4
  lr_milestones: [320]
  init_from: ${NACNET_RUNS:-runs}/cpu-stage1/best.pt
  out_dir: ${NACNET_RUNS:-runs}/cpu-stage2
