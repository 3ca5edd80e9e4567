#!/usr/bin/env bash
# Rebuild the shipped compact weights (geoloftr/weights/): a training site -> renders -> triplets -> train
# Geo-LoFTR and LoFTR with the same data, steps and seed. Every step resumes where it stopped.
#   data | train | all : the shipped weights (all = data, then train)
#   relit              : issue 7's comparison: Geo-LoFTR with the same data and recipe, but I_B relit to each
#                        query's sun (make-triplets --relight); run in $OUT/runs/geoloftr-relit, not shipped
# Override from the environment: SEED (training site, 1-99), STEPS, SIZE, OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
MM=${MM:-.venv/bin/mars-mbl}
OUT=${OUT:-work-data/train}
SEED=${SEED:-1}
STEPS=${STEPS:-400}
SIZE=${SIZE:-160x120}
STAGE=${1:-all}

triplets() {  # OUT_FOLDER [--relight]; make-triplets resumes, skipping the parts already made
  $MM make-triplets --renders "$OUT/renders" --out "$1" --size "$SIZE" --windows-per-query 1 --min-overlap 0.3 \
      --val-fraction 0.1 --seed "$SEED" "${@:2}"
}
train() {  # MODEL TRIPLETS RUN; one thread each: runs share the CPU side by side
  local resume=""; [ -f "$3/last.pt" ] && resume="--resume"
  OMP_NUM_THREADS=1 $MM train --model "$1" --config compact --triplets "$2" --out "$3" \
      --steps "$STEPS" --batch 4 --lr 6e-4 --val-every 100 --ckpt-every 50 --seed 0 $resume
}

if [ "$STAGE" != train ]; then
  [ -f "$OUT/site/site.json" ] || $MM site synth --seed "$SEED" --size 512 --out "$OUT/site"
  $MM render dataset --config configs/train_dataset.toml --site "$OUT/site" --seed "$SEED" --out "$OUT/renders"
fi
if [ "$STAGE" = relit ]; then
  triplets "$OUT/triplets-relit" --relight
  train geoloftr "$OUT/triplets-relit" "$OUT/runs/geoloftr-relit"
  exit 0
fi
[ "$STAGE" = train ] || triplets "$OUT/triplets"
if [ "$STAGE" != data ]; then
  train geoloftr "$OUT/triplets" "$OUT/runs/geoloftr" &
  train loftr "$OUT/triplets" "$OUT/runs/loftr" &
  wait
  # ship the best validation checkpoints (model only: no optimiser state)
  cp "$OUT/runs/geoloftr/best.pt" geoloftr/weights/geoloftr_compact.pt
  cp "$OUT/runs/loftr/best.pt" geoloftr/weights/loftr_compact.pt
fi
