#!/usr/bin/env bash
# The speed record of issue 10 in one go, on a quiet machine (nothing else running):
#   bash benchmarks/speed_record.sh OUT_DIR
# Writes OUT_DIR/*.json and OUT_DIR/*.log (the tables are printed at the end of each log):
#   inference.json        end-to-end ms per pair, shipped + paper-size model, N 500-4000,
#                         fp32 / bf16 / bf16+compile, beside OpenCV MAGSAC++ and PoseLib
#   threads_idle.json     shipped model, N 2000: nacnet's 1-thread default vs torch's default
#                         threads (with and without OMP_WAIT_POLICY=PASSIVE), idle machine
#   threads_busy.json     the same with one core kept busy by a spinning process
#   train.json            training pairs/s and peak memory, d 128 / 256 / 512 x 512 / 1000
#                         matches, fp32 / bf16 / bf16+compile, 1 process and 2 DDP processes
#   trainer.json          the real trainer (cpu-campaign config, side info, bf16) as 1x1, 1x2
#                         threads and 2x1 DDP processes, with and without OMP_WAIT_POLICY=PASSIVE
#   loader.log            the training data stream's pairs/s (benchmarks/loader_speed.py)
# torch.compile's caches (/tmp/torchinductor_$USER) make a second run's compile much shorter:
# the "first call / first step" columns of a run with warm caches state that, not a cold compile.
set -euo pipefail
out=${1:?usage: bash benchmarks/speed_record.sh OUT_DIR}
mkdir -p "$out"
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python}
cd "$here"
log() { echo "[$(date -u +%H:%M:%S)] $*"; }
log "start; load $(cut -d' ' -f1-3 /proc/loadavg)"
$py benchmarks/precision_speed.py --models shipped paper --sizes 500 1000 2000 4000 \
  --variants fp32 bf16 bf16+compile --repeats 5 --json "$out/inference.json" > "$out/inference.log" 2>&1
log "inference done"
$py benchmarks/precision_speed.py --models shipped --sizes 2000 --variants fp32 --repeats 7 --threads-compare \
  --json "$out/threads_idle.json" > "$out/threads_idle.log" 2>&1
$py benchmarks/precision_speed.py --models shipped --sizes 2000 --variants fp32 --repeats 7 --threads-compare \
  --busy --json "$out/threads_busy.json" > "$out/threads_busy.log" 2>&1
log "threads done"
$py benchmarks/train_speed.py --dims 128 256 512 --matches 512 1000 --variants fp32 bf16 bf16+compile \
  --procs 1 2 --batch 8 --steps 3 --json "$out/train.json" > "$out/train.log" 2>&1
log "train_speed done"
$py benchmarks/trainer_parallel.py --steps 60 --skip 20 --setups 1x1 1x2 2x1 --wait passive default \
  --json "$out/trainer.json" -- train.precision=bf16 'model.side_info=[ratio, mutual]' \
  train.init_from=nacnet/weights/nacnet-cpu-v3.pt > "$out/trainer.log" 2>&1
log "trainer_parallel done"
$py benchmarks/loader_speed.py --config cpu-campaign --batches 10 --batch 16 > "$out/loader.log" 2>&1 || true
log "end; load $(cut -d' ' -f1-3 /proc/loadavg)"
