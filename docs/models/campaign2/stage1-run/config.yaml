name: campaign2-stage1-synthetic
seed: 0
model:
  dim: 128
  num_res_blocks: 4
  num_nac_blocks: 3
  input_dim: 4
  noise_scale: 0.003
  leaky_slope: 0.1
  layer_norm_eps: 1.0e-05
  mute_noise: true
  side_info: [ratio, mutual]
loss: {beta_in: 10.0, beta_out: 10.0, weight_cls: 1.0, weight_model: 1.0, weight_noise: 100.0,
  weight_mass: 0.0, weight_prob_mass: 0.0, weight_spread: 0.0, weight_inlier_ess: 0.0,
  model_clamp: 0.1, blocks: all, noise: false}
data:
  root: /work/shared/data
  prepare: true
  prepare_cache_dir: null
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 1.0
        num_pairs: 4000
        seed: 1000
        config: {}
        cache: true
        generator: numpy
    max_matches: 1000
    clean_inliers: true
    augment:
      subset: [500, 1000]
      swap_prob: 0.5
  val:
    sources:
      synthetic:
        type: synthetic
        weight: 1.0
        num_pairs: 64
        seed: 9000
        config: {}
        cache: true
        generator: numpy
    max_pairs: 0
    max_matches: 0
    batch_size: 8
train:
  steps: 1500
  batch_size: 16
  lr: 0.001
  lr_milestones: [1200]
  lr_gamma: 0.1
  adam_betas: [0.9, 0.999]
  adam_eps: 1.0e-08
  weight_decay: 0.0
  ema_decay: 0.0
  grad_clip: 0.5
  model_loss_start: 0
  loss_schedule: []
  init_from: null
  device: auto
  num_workers: 0
  threads: 1
  deterministic: true
  precision: fp32
  compile: false
  log_every: 10
  val_every: 500
  checkpoint_every: 100
  snapshots: false
  select_metric: synthetic/mAP@5
  out_dir: /root/.cache/nacnet/runs/campaign2-stage1-synthetic
  tensorboard: true
  progress: false
