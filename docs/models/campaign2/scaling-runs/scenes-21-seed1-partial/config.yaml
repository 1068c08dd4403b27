name: scenes-21-seed1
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
  side_info: [ratio, mutual]
loss: {beta_in: 10.0, beta_out: 10.0, weight_cls: 1.0, weight_model: 1.0, weight_noise: 100.0,
  weight_mass: 1.0, weight_prob_mass: 0.0, weight_spread: 0.0, weight_inlier_ess: 0.0,
  model_clamp: 0.1, blocks: last, noise: true}
data:
  root: /work/shared/data
  prepare: true
  prepare_cache_dir: null
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.2
        num_pairs: 4000
        seed: 1000
        config: {}
        cache: true
        generator: numpy
      strecha_herzjesusp25:
        type: image_pairs
        weight: 0.038095
        root: null
        sets: [strecha_herzjesusp25]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      bundler_et:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [bundler_et]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      kitti_seq1:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [kitti_seq1]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      ericxu_bonsai:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [ericxu_bonsai]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      vork_statue_of_liberty:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [vork_statue_of_liberty]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      instantngp_fox:
        type: image_pairs
        weight: 0.038095
        root: null
        sets: [instantngp_fox]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      opensfm_lund:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [opensfm_lund]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      lund_door:
        type: image_pairs
        weight: 0.038095
        root: null
        sets: [lund_door]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      ethiopianhead:
        type: image_pairs
        weight: 0.038095
        root: null
        sets: [ethiopianhead]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      photogrammetry_saharov:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [photogrammetry_saharov]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      alicevision_monstree:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [alicevision_monstree]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      dim_cyprus:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [dim_cyprus]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      astrovision_vesta:
        type: image_pairs
        weight: 0.038095
        root: null
        sets: [astrovision_vesta]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      nle_tower:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [nle_tower]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      vggsfm_statue:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [vggsfm_statue]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      vork_duck_queen:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [vork_duck_queen]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      scodive_tea_box:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [scodive_tea_box]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      nerfdb_beer:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [nerfdb_beer]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      vork_blowtorch:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [vork_blowtorch]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      zhouyou_milk:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [zhouyou_milk]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      alexander_bust:
        type: image_pairs
        weight: 0.038095
        root: /root/.cache/nacnet/registry_sets
        sets: [alexander_bust]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
    max_matches: 1000
    clean_inliers: false
    augment:
      subset: [500, 1000]
      swap_prob: 0.5
      tilt_prob: 0.5
      max_tilt_deg: 15
  val:
    sources:
      heldout:
        type: image_pairs
        weight: 1.0
        root: null
        sets: [strecha_castlep30, sceaux_castle, middlebury_dino, bundler_kermit]
        exclude: []
        max_keypoints: 2000
        cache_dir: null
        cache: true
      photos:
        type: image_pairs
        weight: 1.0
        root: /root/.cache/nacnet/registry_sets
        sets: [hloc_sacre_coeur, vggsfm_british_museum, kitti_seq2, vork_mother_child,
          vggsfm_kitchen, gsdata_room, odm_cmvs_hall, snowmiku_plush]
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
        generator: numpy
    max_pairs: 0
    max_matches: 0
    batch_size: 8
train:
  steps: 1000
  batch_size: 16
  lr: 0.0001
  lr_milestones: [800]
  lr_gamma: 0.3
  adam_betas: [0.9, 0.999]
  adam_eps: 1.0e-08
  weight_decay: 0.0
  ema_decay: 0.999
  grad_clip: 0.5
  model_loss_start: 0
  loss_schedule: []
  init_from: ~/.cache/nacnet/runs/campaign2-stage1-synthetic/weights.pt
  device: auto
  num_workers: 0
  threads: 1
  deterministic: true
  precision: fp32
  compile: false
  log_every: 10
  val_every: 500
  checkpoint_every: 100
  snapshots: true
  select_metric: photos/mAP@5
  out_dir: /root/.cache/nacnet/runs/campaign2-scaling/scenes-21-seed1
  tensorboard: true
  progress: false
