# NACNet, CPU training campaign (issue 13): stage 2 (noisy, denoising) continued from the
# shipped nacnet-cpu-v2, on every real scene with GT that validation does not use, plus
# synthetic pairs. Validation scenes (never trained on, by any model of this lineage):
# strecha_castlep30 (building), middlebury_dino (object), sceaux_castle (building),
# bundler_kermit (object). Photo-folder sets (`nacnet prepare --from photos`) are added as
# further training sources (`data.train.sources.photos.root=...`) when built.
base: cpu-stage2
name: cpu-campaign
seed: 0
model:
  side_info: []  # the paper's 4-channel input; the side-information variant sets [ratio, mutual]
data:
  precompute: true
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.2
        num_pairs: 4000
        seed: 1000
      dev:
        type: image_pairs
        weight: 0.8
        sets: [instantngp_fox, lund_door, strecha_herzjesusp25, astrovision_vesta, ethiopianhead]
    max_matches: 1000
    augment:
      subset: [500, 1000]
      swap_prob: 0.5
  val:
    sources:
      heldout:
        type: image_pairs
        sets: [strecha_castlep30, middlebury_dino, sceaux_castle, bundler_kermit]
      synthetic:
        type: synthetic
        num_pairs: 64
        seed: 9000
train:
  steps: 20000
  batch_size: 16
  lr: 3.0e-4
  lr_milestones: []
  val_every: 250
  checkpoint_every: 100
  threads: 1
  select_metric: heldout/mAP@5
  init_from: nacnet/weights/nacnet-cpu-v2.pt
  out_dir: ${NACNET_RUNS:-runs}/cpu-campaign
