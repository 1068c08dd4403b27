# Training campaign 2 (issue 22), the long run's data: every TRAINING scene of the scene registry
# (datasets/registry.json, role "training": 5 shared GT sets + 16 photo sets) plus today's
# coordinate-synthetic share, validated on the registry's fixed validation scenes (433 pairs of
# five kinds; the wide-baseline group is scored by benchmarks/validation_registry.py). Rendered
# pairs lost their small experiment (issue 21): add them at most as a 0.1-0.2 share
# (`data.train.sources.rendered`) in a run of >= 20,000 pairs with two seeds.
#
# Build the photo sets once per machine (18 s, no SfM mapper):
#   nacnet prepare --from registry datasets --out ~/.cache/nacnet/registry_sets
# then (both cores: two DDP processes with one thread each, ~32 pairs/s measured on this 2-core
# CPU in fp32, docs/training.md):
#   NACNET_REGISTRY_SETS=~/.cache/nacnet/registry_sets nacnet train --nproc 2 \
#       --config docs/models/campaign2/all-scenes.yaml
# The scene-scaling runs (issue 22 item 1) override `data.train.sources.photos.sets` /
# `data.train.sources.dev.sets` with nested subsets and `train.init_from` with one synthetic-only
# start.
base: cpu-stage2
name: campaign2-all-scenes
seed: 0
model:
  side_info: [ratio, mutual]  # as the shipped nacnet-cpu-v5
data:
  precompute: true
  train:
    sources:
      synthetic:
        type: synthetic
        weight: 0.2
        num_pairs: 4000
        seed: 1000
      dev:  # the base config's name, so that this list replaces its one
        type: image_pairs
        weight: 0.3
        sets: [lund_door, strecha_herzjesusp25, instantngp_fox, ethiopianhead, astrovision_vesta]
      photos:
        type: image_pairs
        weight: 0.5
        root: ${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}
        sets: [nle_tower, bundler_et, vggsfm_statue, dim_cyprus, kitti_seq1, vork_duck_queen,
               alicevision_monstree, opensfm_lund, photogrammetry_saharov, scodive_tea_box,
               nerfdb_beer, ericxu_bonsai, vork_blowtorch, vork_statue_of_liberty, zhouyou_milk,
               alexander_bust]
    max_matches: 1000
    augment:
      subset: [500, 1000]
      swap_prob: 0.5
  val:
    sources:
      heldout:  # the base config's name (replaced); the true-GT validation scenes
        type: image_pairs
        sets: [strecha_castlep30, sceaux_castle, middlebury_dino, bundler_kermit]
      photos:
        type: image_pairs
        root: ${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}
        sets: [hloc_sacre_coeur, vggsfm_british_museum, kitti_seq2, vork_mother_child,
               vggsfm_kitchen, gsdata_room, odm_cmvs_hall, snowmiku_plush]
train:
  steps: 20000
  batch_size: 16
  lr: 3.0e-5
  lr_milestones: []
  val_every: 500
  checkpoint_every: 100
  threads: 1
  select_metric: photos/mAP@5  # 306 of the 433 pairs, 8 scenes; pre-register the final rule (issue 22)
  init_from: nacnet/weights/nacnet-cpu-v5.pt
  out_dir: ${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-all-scenes
