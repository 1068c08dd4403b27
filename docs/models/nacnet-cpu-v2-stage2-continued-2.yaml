name: cpu-stage2
seed: 1
model:
  dim: 128
  num_res_blocks: 4
  num_nac_blocks: 3
  input_dim: 4
  noise_scale: 0.003
  leaky_slope: 0.1
  layer_norm_eps: 1.0e-05
  mute_noise: false
loss:
  beta_in: 10.0
  beta_out: 10.0
  weight_cls: 1.0
  weight_model: 1.0
  weight_noise: 100.0
  model_clamp: 0.1
  blocks: last
  noise: true
data:
  root: ../shared/data
  prepare: true
  prepare_cache_dir: null
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.2
        num_pairs: 2000
        seed: 1000
        config: {}
        cache: true
      dev:
        type: image_pairs
        weight: 0.8
        root: null
        sets:
        - instantngp_fox
        - lund_door
        - strecha_herzjesusp25
        - astrovision_vesta
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
    max_matches: 800
    clean_inliers: false
    augment:
      subset:
      - 400
      - 800
      swap_prob: 0.5
  val:
    sources:
      heldout:
        type: image_pairs
        weight: 1.0
        root: null
        sets:
        - strecha_castlep30
        - middlebury_dino
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      synthetic:
        type: synthetic
        weight: 1.0
        num_pairs: 64
        seed: 9000
        config: {}
        cache: true
    max_pairs: 0
    max_matches: 0
    batch_size: 8
train:
  steps: 2800
  batch_size: 16
  lr: 0.0003
  lr_milestones:
  - 2400
  lr_gamma: 0.1
  adam_betas:
  - 0.9
  - 0.999
  adam_eps: 1.0e-08
  weight_decay: 0.0
  grad_clip: 0.5
  model_loss_start: 0
  loss_schedule: []
  init_from: runs/v2/B/last.pt
  device: auto
  num_workers: 0
  threads: 1
  deterministic: true
  log_every: 10
  val_every: 400
  checkpoint_every: 200
  select_metric: heldout/mAP@5
  out_dir: runs/v2/C
  tensorboard: true
  progress: false
