# NACNet, CPU config, stage 1 (noise-free): a smaller model that trains on a 2-core CPU.
# Data: synthetic pairs + the shared development sets, minus the two held-out validation
# scenes (strecha_castlep30: the demo pair comes from it; middlebury_dino).
# Stage 1 (paper Sec. 3.2, 4.6): GT inliers of the input replaced by their noise-free positions, noise heads
# muted, loss on all NAC blocks, no noise loss.
name: cpu-stage1
seed: 0
model:
  dim: 128
  num_res_blocks: 4
  num_nac_blocks: 3
  mute_noise: true
loss:
  blocks: all
  noise: false
  beta_in: 10.0  # the official code's stage 1: 10 x (mean outlier BCE + mean inlier BCE)
data:
  root: ${NACNET_SHARED_DATA:-../shared/data}
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.5
        num_pairs: 2000
        seed: 1000
      dev:
        type: image_pairs
        weight: 0.5
        sets: [instantngp_fox, lund_door, strecha_herzjesusp25, astrovision_vesta]
    max_matches: 800
    clean_inliers: true
    augment:
      subset: [400, 800]
      swap_prob: 0.5
  val:
    sources:
      heldout:
        type: image_pairs
        sets: [strecha_castlep30, middlebury_dino]
      synthetic:
        type: synthetic
        num_pairs: 64
        seed: 9000
    batch_size: 8
train:
  steps: 800
  batch_size: 16
  lr: 1.0e-3
  lr_milestones: [600]
  lr_gamma: 0.1
  grad_clip: 0.5
  val_every: 200
  checkpoint_every: 100
  log_every: 10
  threads: 1  # one torch thread: on a shared 2-core machine 2 threads ran 5-10x slower
  select_metric: heldout/mAP@5
  out_dir: ${NACNET_RUNS:-runs}/cpu-stage1
