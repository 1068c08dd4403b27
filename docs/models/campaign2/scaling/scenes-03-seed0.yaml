# Campaign 2 scene-scaling run (issue 22): 3 training scenes, seed 0.
# Written by `python benchmarks/scene_scaling.py configs`; scenes: strecha_herzjesusp25, bundler_et, kitti_seq1.
name: scenes-03-seed0
seed: 0
model:
  dim: 128
  num_res_blocks: 4
  num_nac_blocks: 3
  mute_noise: false
  side_info:
  - ratio
  - mutual
loss:
  blocks: last
  noise: true
  beta_in: 10.0
  beta_out: 10.0
  weight_noise: 100.0
  weight_mass: 1.0
  model_clamp: 0.1
data:
  root: ${NACNET_SHARED_DATA:-../shared/data}
  precompute: true
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.2
        num_pairs: 4000
        seed: 1000
      strecha_herzjesusp25:
        type: image_pairs
        weight: 0.266667
        sets:
        - strecha_herzjesusp25
      bundler_et:
        type: image_pairs
        weight: 0.266667
        sets:
        - bundler_et
        root: ${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}
      kitti_seq1:
        type: image_pairs
        weight: 0.266667
        sets:
        - kitti_seq1
        root: ${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}
    max_matches: 1000
    clean_inliers: false
    augment:
      subset:
      - 500
      - 1000
      swap_prob: 0.5
      tilt_prob: 0.5
      max_tilt_deg: 15
  val:
    sources:
      heldout:
        type: image_pairs
        sets:
        - strecha_castlep30
        - sceaux_castle
        - middlebury_dino
        - bundler_kermit
      photos:
        type: image_pairs
        root: ${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}
        sets:
        - hloc_sacre_coeur
        - vggsfm_british_museum
        - kitti_seq2
        - vork_mother_child
        - vggsfm_kitchen
        - gsdata_room
        - odm_cmvs_hall
        - snowmiku_plush
      synthetic:
        type: synthetic
        num_pairs: 64
        seed: 9000
    batch_size: 8
train:
  steps: 1000
  batch_size: 16
  lr: 0.0001
  lr_milestones:
  - 800
  lr_gamma: 0.3
  ema_decay: 0.999
  grad_clip: 0.5
  val_every: 500
  checkpoint_every: 100
  log_every: 10
  threads: 1
  precision: fp32
  snapshots: true
  select_metric: photos/mAP@5
  init_from: ${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-stage1-synthetic/weights.pt
  progress: false
  out_dir: ${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-scaling/scenes-03-seed0
