# Campaign 2 (issue 22), the common start of every scene-scaling run: stage 1 (noise-free, paper
# Sec. 3.2 / 4.6) on coordinate-synthetic pairs only, from random initialization, so that no run of
# the curve starts from a model that has seen a real scene. Same architecture as nacnet-cpu-v5
# (d = 128, 4 residual blocks, 3 NAC blocks, side information [ratio, mutual]).
#   nacnet train --nproc 2 --config docs/models/campaign2/stage1-synthetic.yaml
# The run's final weights (weights.pt, not a validation-selected step) start every scaling run.
name: campaign2-stage1-synthetic
seed: 0
model:
  dim: 128
  num_res_blocks: 4
  num_nac_blocks: 3
  mute_noise: true
  side_info: [ratio, mutual]
loss:
  blocks: all
  noise: false
  beta_in: 10.0
  beta_out: 10.0
data:
  root: ${NACNET_SHARED_DATA:-../shared/data}
  precompute: true
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 1.0
        num_pairs: 4000
        seed: 1000
    max_matches: 1000
    clean_inliers: true
    augment:
      subset: [500, 1000]
      swap_prob: 0.5
  val:
    sources:
      synthetic:
        type: synthetic
        num_pairs: 64
        seed: 9000
    batch_size: 8
train:
  steps: 1500
  batch_size: 16
  lr: 1.0e-3
  lr_milestones: [1200]
  lr_gamma: 0.1
  grad_clip: 0.5
  val_every: 500
  checkpoint_every: 100
  log_every: 10
  threads: 1
  precision: fp32
  select_metric: synthetic/mAP@5
  progress: false
  out_dir: ${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-stage1-synthetic
