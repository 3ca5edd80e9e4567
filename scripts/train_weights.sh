#!/usr/bin/env bash
# Rebuild the shipped Geo-LoFTR / LoFTR weights (issue 12) with one command. Every step resumes where it
# stopped (sites are kept, renders and triplets skip what their manifests list, training takes --resume).
#   sites | renders | triplets | train | ship | all (default: all, in that order); relit: the relit pair, tuned: it
#   continued with the ALIKED blocks trained, oracle: the tuned Geo-LoFTR with true-surface depth, ungated: it
#   continued with depth-only windows past the gates, relief: a Geo-LoFTR from the tuned LoFTR whose depth
#   branch is pretrained (docs/models.md), sunlit: the same with the DTM shaded by the query's sun, beside its
#   LoFTR twin continued the same way; sunlit-plain: that pair on the map windows as they are, from the plain LoFTR;
#   sunlit-plain-more: that pair continued on the four training sites (sessions 1-14 trained on sites 1-2 only)
# Override from the environment: OUT (work folder), JOBS (parallel shards, default 2), STEPS (stage 3).
set -euo pipefail
cd "$(dirname "$0")/.."
MM=${MM:-.venv/bin/mars-mbl}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-work-data/train12}
JOBS=${JOBS:-2}
STEPS=${STEPS:-300}
STAGE=${1:-all}
SITES=$($PY -c "import tomllib; d = tomllib.load(open('configs/train_sites.toml', 'rb'))
for s in d['site']: print(s['seed'], d['size_m'], s['craters'], s['rocks'], s['sand'], s['relief'])")

want() { [ "$STAGE" = all ] || [ "$STAGE" = "$1" ]; }
mkdir -p "$OUT/logs"
shards() {  # NAME COMMAND...: run JOBS shards of a sharded command side by side, one thread each
  local name=$1 pids=() k; shift
  for ((k = 0; k < JOBS; k++)); do
    OMP_NUM_THREADS=1 "$@" --shard "$k/$JOBS" > "$OUT/logs/$name-$k.log" 2>&1 & pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
}

if want sites; then
  while read -r seed size craters rocks sand relief; do
    [ -f "$OUT/site$seed/site.json" ] || $MM site synth --seed "$seed" --size "$size" --craters "$craters" \
      --rocks "$rocks" --sand "$sand" --relief "$relief" --stereo-failures --out "$OUT/site$seed"
  done <<< "$SITES"
fi
if want renders; then
  while read -r seed _; do
    shards "render$seed" $MM render dataset --config configs/train_suns.toml --site "$OUT/site$seed" --seed "$seed" \
      --out "$OUT/renders$seed"
  done <<< "$SITES"
fi
RENDERS=()
while read -r seed _; do RENDERS+=(--renders "$OUT/renders$seed"); done <<< "$SITES"
if want triplets; then  # 320x240 triplets, each query with 8 maps spread over the sun changes
  shards triplets $MM make-triplets "${RENDERS[@]}" --out "$OUT/triplets" --size 320x240 --windows-per-query 1 \
    --min-overlap 0.3 --maps-per-query 8 --val-fraction 0.05 --seed 0
fi
train() {  # MODEL CONFIG RUN OPTION...: one thread each, so runs share the CPU side by side; resumes
  local resume=""; [ -f "$3/last.pt" ] && resume="--resume"
  OMP_NUM_THREADS=1 $MM train --model "$1" --config "$2" --triplets "${OUT_T:-$OUT/triplets}" --out "$3" --batch 4 \
    --val-every 50 --val-max 48 --ckpt-every 25 --seed 0 "${@:4}" $resume > "$OUT/logs/train-$(basename "$3").log" 2>&1
}
R=$OUT/runs
if want train; then
  # 1. LoFTR on the pretrained ALIKED image branch (300-step schedule, stopped at 100 for the CPU budget),
  #    and beside it, for the backbone comparison at equal CPU time, Geo-LoFTR from scratch on the
  #    ALIKED branch and on the ResNet-FPN (stopped early: docs/models.md)
  train loftr aliked "$R/loftr-aliked" --steps 300 --lr 6e-4 --stop-at 100 &
  train geoloftr aliked "$R/geoloftr-aliked-scratch" --steps 300 --lr 6e-4 --stop-at 50 &
  train geoloftr compact "$R/geoloftr-compact" --steps 300 --lr 6e-4 --stop-at 25 &
  wait
  # 2. the paper's ablation: Geo-LoFTR and LoFTR fine-tuned from that LoFTR with the same data, recipe,
  #    steps and seed (Geo-LoFTR's gated mergers start closed, so it starts as the LoFTR; its depth branch
  #    and mergers, new, learn at 10x the rate: at 1x their gates had opened by 0.004 after 100 steps);
  #    a 600-step cosine stopped at its half for the CPU budget
  init=$R/loftr-aliked/last.pt
  train geoloftr aliked "$R/geoloftr-ft" --init "$init" --steps 600 --stop-at 300 --lr 3e-4 --geo-lr-scale 10 \
    --warmup 10 --val-every 100 --ckpt-every 50 &
  train loftr aliked "$R/loftr-ft" --init "$init" --steps 600 --stop-at 300 --lr 3e-4 --warmup 10 --val-every 100 \
    --ckpt-every 50 &
  wait
  # 3. the next 300 steps as a new cosine from the step-300 pair (the rate stage 2 had reached): Geo-LoFTR
  #    sees half its map windows by depth alone (image blanked) and its gates learn at their own rate,
  #    because after stage 2 the coarse merger, the one that decides which cells match, added 5% to the
  #    map's features; the LoFTR twin takes the same schedule
  train geoloftr aliked "$R/geoloftr-drop" --init "$R/geoloftr-ft/step300.pt" --steps "$STEPS" --lr 1.5e-4 \
    --geo-lr-scale 10 --gate-lr 0.01 --warmup 5 --map-image-dropout 0.5 --val-every 100 --ckpt-every 25 &
  train loftr aliked "$R/loftr-ft2" --init "$R/loftr-ft/step300.pt" --steps "$STEPS" --lr 1.5e-4 --warmup 5 \
    --val-every 100 --ckpt-every 25 &
  wait
fi
if [ "$STAGE" = relit ]; then  # the relit pair: both models of the stage-2 ablation continued on I_B relit
  # to each query's sun (what `localize --relight` feeds them), the same windows, schedule and seed
  shards triplets-relit $MM make-triplets "${RENDERS[@]}" --out "$OUT/triplets-relit" --size 320x240 \
    --windows-per-query 1 --min-overlap 0.3 --maps-per-query 8 --val-fraction 0.05 --seed 0 --relight
  T=$OUT/triplets-relit
  OUT_T=$T train geoloftr aliked "$R/geoloftr-relit" --init "$R/geoloftr-ft/step300.pt" --steps "$STEPS" \
    --lr 1.5e-4 --geo-lr-scale 10 --gate-lr 0.01 --warmup 5 --val-every 50 --ckpt-every 25 &
  OUT_T=$T train loftr aliked "$R/loftr-relit" --init "$R/loftr-ft/step300.pt" --steps "$STEPS" --lr 1.5e-4 \
    --warmup 5 --val-every 50 --ckpt-every 25 &
  wait
fi
if [ "$STAGE" = tuned ]; then  # the relit pair continued with ALIKED's pretrained blocks trained too, at 0.3x the
  # rate (config aliked-tuned): the fine stage's precision is what limits the relit pair (docs/models.md)
  T=$OUT/triplets-relit
  # (session 7: 400 steps asked, both best at step 200; the Geo-LoFTR stopped at 214 for the budget)
  OUT_T=$T train geoloftr aliked-tuned "$R/geoloftr-tuned" --init "$R/geoloftr-relit/last.pt" --steps "$STEPS" \
    --lr 1e-4 --backbone-lr-scale 0.3 --geo-lr-scale 10 --gate-lr 0.01 --warmup 10 --val-every 50 --ckpt-every 25 &
  OUT_T=$T train loftr aliked-tuned "$R/loftr-tuned" --init "$R/loftr-relit/last.pt" --steps "$STEPS" --lr 1e-4 \
    --backbone-lr-scale 0.3 --warmup 10 --val-every 50 --ckpt-every 25 &
  wait
fi
if [ "$STAGE" = oracle ]; then  # the tuned Geo-LoFTR's run with the true surface as its depth: what a perfect DTM
  # would buy (an oracle, never shipped; docs/models.md). Session 8: stopped at step 200, the tuned pair's step
  OUT_T=$OUT/triplets-relit train geoloftr aliked-tuned "$R/geoloftr-oracle" --init "$R/geoloftr-relit/last.pt" \
    --steps 400 --stop-at 200 --lr 1e-4 --backbone-lr-scale 0.3 --geo-lr-scale 10 --gate-lr 0.01 --warmup 10 \
    --depth-input truth
fi
if [ "$STAGE" = ungated ]; then  # the tuned Geo-LoFTR continued with half its map windows shown by depth alone and
  # passed ungated, so its depth branch gets the gradient a closed gate withheld (docs/models.md, session 9)
  OUT_T=$OUT/triplets-relit train geoloftr aliked-tuned "$R/geoloftr-ungated" --init "$R/geoloftr-tuned/best.pt" \
    --steps "$STEPS" --lr 5e-5 --backbone-lr-scale 0.3 --geo-lr-scale 20 --gate-lr 0.01 --warmup 5 \
    --map-image-dropout 0.5 --ungated-dropout --val-every 50 --ckpt-every 25
fi
if [ "$STAGE" = relief ]; then  # Geo-LoFTR from the tuned LoFTR with a pretrained depth branch (config aliked-relief:
  # ALIKED's frozen blocks on a shaded relief of I_C), half its windows by depth alone past the gates (session 10)
  OUT_T=$OUT/triplets-relit train geoloftr aliked-relief "$R/geoloftr-relief" --init "$R/loftr-tuned/best.pt" \
    --steps "$STEPS" --lr 1e-4 --backbone-lr-scale 0.3 --geo-lr-scale 10 --gate-lr 0.01 --warmup 10 \
    --map-image-dropout 0.5 --ungated-dropout --val-every 50 --ckpt-every 25
fi
if [ "$STAGE" = sunlit ] || [ "$STAGE" = sunlit-plain ]; then  # Geo-LoFTR from a LoFTR whose depth branch sees the
  # DTM shaded by the query's sun (config aliked-sunlit: what the query shows of the shape), half its windows by depth
  # alone past the gates; beside it the LoFTR twin, the same start, data, schedule and seed (docs/models.md).
  # sunlit (session 13): on relit windows, from the tuned relit LoFTR (its run's best, else the shipped weights);
  # sunlit-plain (session 14): the paper's ablation, on the map windows as they are, from the plain LoFTR
  if [ "$STAGE" = sunlit ]; then
    T=$OUT/triplets-relit geo=geoloftr-sunlit twin=loftr-sunlit-twin
    init=$R/loftr-tuned/best.pt; [ -f "$init" ] || init=geoloftr/weights/loftr_aliked_relit.pt
  else
    T=$OUT/triplets geo=geoloftr-sunlit-plain twin=loftr-sunlit-plain-twin
    init=$R/loftr-ft/step300.pt; [ -f "$init" ] || init=geoloftr/weights/loftr_aliked.pt
  fi
  OUT_T=$T train geoloftr aliked-sunlit "$R/$geo" --init "$init" --steps "$STEPS" \
    --lr 1e-4 --backbone-lr-scale 0.3 --geo-lr-scale 10 --gate-lr 0.01 --warmup 10 --map-image-dropout 0.5 \
    --ungated-dropout --val-every 50 --ckpt-every 25 &
  OUT_T=$T train loftr aliked-tuned "$R/$twin" --init "$init" --steps "$STEPS" \
    --lr 1e-4 --backbone-lr-scale 0.3 --warmup 10 --val-every 50 --ckpt-every 25 &
  wait
fi
if [ "$STAGE" = sunlit-plain-more ]; then  # session 15: the sunlit-plain pair continued, the same recipe and seed, on
  # the plain triplets of all four training sites (sites 3-4 new: boulders and sand, dunes), a new cosine at half the
  # rate (its held-out right matches were still rising at step 300); the twin the same way
  for pair in "geoloftr aliked-sunlit geoloftr-sunlit-plain geoloftr-sunlit-plain-more --geo-lr-scale 10 --gate-lr 0.01 \
--map-image-dropout 0.5 --ungated-dropout" "loftr aliked-tuned loftr-sunlit-plain-twin loftr-sunlit-plain-more-twin"; do
    read -r model conf from run opts <<< "$pair"
    # shellcheck disable=SC2086  # opts: several options
    train "$model" "$conf" "$R/$run" --init "$R/$from/last.pt" --steps "$STEPS" --lr 5e-5 --backbone-lr-scale 0.3 \
      --warmup 5 --val-every 50 --ckpt-every 25 $opts &
  done
  wait
fi
if want ship; then  # model only: the plain pair (the stage-2 pair at its step 300, stage 3 did not beat it: docs/models.md), and
  # for map windows relit to the query's sun the tuned pair at its best validation (step 200 of both; after
  # `relit` and `tuned`), else the relit pair; the Geo-LoFTR of `sunlit` where it was trained
  relit_geo=geoloftr-relit/last relit_loftr=loftr-relit/last
  [ -f "$R/geoloftr-tuned/best.pt" ] && [ -f "$R/loftr-tuned/best.pt" ] && relit_geo=geoloftr-tuned/best relit_loftr=loftr-tuned/best
  # session 13: the relit Geo-LoFTR is the one whose depth branch is lit by the query's sun (after `sunlit`: it
  # localized 36 of 40 on the benchmark's sun-az offsets against the tuned one's 29); the LoFTR stays the tuned one
  [ -f "$R/geoloftr-sunlit/last.pt" ] && relit_geo=geoloftr-sunlit/last
  # session 14: the plain pair is the sunlit-plain ablation (after `sunlit-plain`: its Geo-LoFTR localized 7 of 40
  # sun-az offsets within 1 m where its twin and the stage-2 pair got 0, both 8 of 8 at the same sun)
  plain_geo=geoloftr-ft/step300 plain_loftr=loftr-ft/step300
  [ -f "$R/geoloftr-sunlit-plain/last.pt" ] && [ -f "$R/loftr-sunlit-plain-twin/last.pt" ] && \
    plain_geo=geoloftr-sunlit-plain/last plain_loftr=loftr-sunlit-plain-twin/last
  # session 15: that pair continued on the four sites (after `sunlit-plain-more`: above it in every |dAZ| bin of
  # the benchmark validation, both models)
  [ -f "$R/geoloftr-sunlit-plain-more/last.pt" ] && [ -f "$R/loftr-sunlit-plain-more-twin/last.pt" ] && \
    plain_geo=geoloftr-sunlit-plain-more/last plain_loftr=loftr-sunlit-plain-more-twin/last
  for ship in "$plain_geo geoloftr_aliked plain" "$plain_loftr loftr_aliked plain" \
              "$relit_geo geoloftr_aliked_relit relit" "$relit_loftr loftr_aliked_relit relit"; do
    read -r run name input <<< "$ship"
    [ -f "$R/$run.pt" ] || continue
    $PY -c "import sys; from geoloftr.checkpoints import load_model, read_checkpoint, save_checkpoint
c = read_checkpoint(sys.argv[1]); extra = {k: v for k, v in c['extra'].items() if k != 'train'}
save_checkpoint(sys.argv[2], load_model(sys.argv[1]), c['config_name'], {**extra, 'map_input': sys.argv[3]})" \
      "$R/$run.pt" "geoloftr/weights/$name.pt" "$input"
    # the fine heat map's sharpness, calibrated on held-out triplets of what the model sees (docs/models.md)
    trip=$OUT/triplets; [ "$input" = relit ] && trip=$OUT/triplets-relit
    OMP_NUM_THREADS=$JOBS $PY -m mbl.bench.fine_sharpness "geoloftr/weights/$name.pt" --triplets "$trip" --max-pairs 48 \
      --write "geoloftr/weights/$name.pt" --out "docs/results/fine-sharpness/$name.json"
  done
fi
