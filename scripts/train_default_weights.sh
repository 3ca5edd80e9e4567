#!/usr/bin/env bash
# Rebuild the shipped compact weights (geoloftr/weights/): a training site -> renders -> triplets -> train
# Geo-LoFTR and LoFTR with the same data, steps and seed. Every step resumes where it stopped.
# Override from the environment: SEED (training site, 1-99), STEPS, SIZE, OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
MM=${MM:-.venv/bin/mars-mbl}
OUT=${OUT:-work-data/train}
SEED=${SEED:-1}
STEPS=${STEPS:-400}
SIZE=${SIZE:-160x120}
STAGE=${1:-all}   # data | train | all

if [ "$STAGE" != train ]; then
  [ -f "$OUT/site/site.json" ] || $MM site synth --seed "$SEED" --size 512 --out "$OUT/site"
  $MM render dataset --config configs/train_dataset.toml --site "$OUT/site" --seed "$SEED" --out "$OUT/renders"
  [ -f "$OUT/triplets/manifest.json" ] || $MM make-triplets --renders "$OUT/renders" --out "$OUT/triplets" \
      --size "$SIZE" --windows-per-query 1 --min-overlap 0.3 --val-fraction 0.1 --seed "$SEED"
fi
if [ "$STAGE" != data ]; then
  for model in geoloftr loftr; do
    run="$OUT/runs/$model"
    resume=""; [ -f "$run/last.pt" ] && resume="--resume"
    # one thread each: the two runs share the CPU side by side
    OMP_NUM_THREADS=1 $MM train --model "$model" --config compact --triplets "$OUT/triplets" --out "$run" \
        --steps "$STEPS" --batch 4 --lr 6e-4 --val-every 100 --ckpt-every 50 --seed 0 $resume &
  done
  wait
fi
if [ "$STAGE" != data ]; then
  # ship the best validation checkpoints (model only: no optimiser state)
  cp "$OUT/runs/geoloftr/best.pt" geoloftr/weights/geoloftr_compact.pt
  cp "$OUT/runs/loftr/best.pt" geoloftr/weights/loftr_compact.pt
fi
