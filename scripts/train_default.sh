#!/usr/bin/env bash
# Train the shipped default HETT checkpoint on the built-in synthetic city and install it as
# hett_uav/assets/hett_default.safetensors (+ .json). The one documented command for it:
#
#     bash scripts/train_default.sh
#
# Budget: at most an hour on 2 CPU cores. Three phases:
# 1. the view path (`hett-uav train-viewpath`, policy/viewpath.py): a 112 px RGB + height-above-ground CNN
#    conditioned on the instruction token by token, trained on dense near-target walks of train_seen to say
#    where the described target is (a heatmap): 1,200 steps on 6,000 walks over the built-in city's 4
#    training maps and the 32 training maps of two more synthetic cities (TRAIN_CITIES; the unseen maps it is
#    scored on stay unseen). It is HETT's view encoder: its pooled feature map gives the visual tokens, its
#    heatmap the fine stage's heatmap token and the grounding memory's candidates.
# 2. HETT (`hett-uav train`) on top of it, the view path frozen and its outputs cached per visited state: a goal
#    warm-up of the coarse stage on translated copies of the training problems, then DAgger iterations
#    (teacher-forced + student rollouts, teacher relabelling) whose every step also keeps the goal loss on
#    translated problems (--goal-aux); rollouts, validation and the kept weights use a moving average of the
#    weights (--ema); the best iteration on SR over 96 val_unseen episodes is kept. The policy flies without
#    the grounding memory (memory=off: with the view path's heatmap as memory, memory=model, the same
#    weights scored 6 points lower on val_unseen, docs/results/issue10.md); `--memory model` still turns it on.
# 3. the stop threshold (`hett-uav tune-stop`): one run of the whole val_unseen split that never stops on
#    progress scores every threshold; the one-standard-error rule keeps the best SPL among those whose SR
#    is within one SE of the best (SR alone picks a threshold that never fires), among the thresholds whose
#    stop ends most of their successes (`--min-stop-share`, 0.5) and whose SR is within 2 SE of the best (a stop
#    that costs more is not forced: then every threshold takes part).
# The shipped checkpoint is phase 2 and 3 of `SEED=1 THREADS=1 VIEW_PATH=<phase 1 of the SEED=0 run>`: the best
# of phase-2 seeds 0, 1, 2 on val_unseen SR (one recipe spans 6 points of test_unseen SR across seeds;
# docs/results/issue10.md). The shipped file holds that view path, so VIEW_PATH=hett_uav/assets/hett_default.safetensors
# reruns it.
# Environment overrides: OUT (run folder), THREADS, SEED, DATA (a CityNav root instead of the built-in city),
# VIEW_PATH (an already trained view path: phase 1 is skipped), TRAIN_CITIES (seeds of the extra cities phase 1
# walks; empty: none, the default on a DATA root), the recipe sizes WARMUP, AUX, EMA, ITERS,
# EPISODES, STEPS, VAL, and for the ablation rows of scripts/run_ablations.sh (same recipe): EXTRA (more
# `hett-uav train` arguments) and INSTALL=0. ENCODER=darknet trains the earlier recipe's model (the random
# frozen Darknet as view encoder, no view path, no memory).
set -euo pipefail
cd "$(dirname "$0")/.."
HETT=${HETT:-hett-uav}
OUT=${OUT:-runs/hett_default}
THREADS=${THREADS:-2}
DATA_ARGS=()
if [[ -n "${DATA:-}" ]]; then DATA_ARGS=(--data "$DATA"); fi
ARGS=("${DATA_ARGS[@]}")
if [[ "${ENCODER:-viewpath}" == viewpath ]]; then
  VIEW_PATH=${VIEW_PATH:-}
  if [[ -z "$VIEW_PATH" ]]; then
    VIEW_PATH=$OUT/viewpath.safetensors
    mkdir -p "$OUT"
    VP_ARGS=("${DATA_ARGS[@]}")
    # more maps for the view path: the train_seen maps of more synthetic cities, one per seed in TRAIN_CITIES
    # (16 maps each; generated once into $OUT/cities; their unseen maps are never walked). Default: seeds 7 and
    # 8 on the built-in city, none on a DATA root (set TRAIN_CITIES to add them to real data too)
    if [[ -z "${DATA:-}" ]]; then TRAIN_CITIES=${TRAIN_CITIES-7 8}; else TRAIN_CITIES=${TRAIN_CITIES-}; fi
    for seed in $TRAIN_CITIES; do
      city=$OUT/cities/seed-$seed
      if [[ ! -f $city/synth.json ]]; then
        $HETT data synth --out "$city" --seed "$seed" --n-seen-maps 16 --n-val-unseen-maps 1 \
          --n-test-unseen-maps 1 --no-progress
      fi
      VP_ARGS+=(--train-data "$city")
    done
    # an ablation on the original annotations (EXTRA --original) walks to their targets too: its vocabulary
    # is theirs, which HETT's training requires of the view path it loads
    if [[ " ${EXTRA:-} " == *" --original "* ]]; then VP_ARGS+=(--original); fi
    $HETT train-viewpath "${VP_ARGS[@]}" --walks 6000 --steps 1200 --rounds 4 --out "$VIEW_PATH" \
      --seed "${SEED:-0}" --threads "$THREADS"
  fi
  ARGS+=(--view-path-init "$VIEW_PATH" --model view_encoder=viewpath --model progress_weight=1.0
         --policy memory=off)
elif [[ "${ENCODER}" != darknet ]]; then
  echo "train_default.sh: ENCODER must be viewpath or darknet, got '$ENCODER'" >&2
  exit 2
fi
# shellcheck disable=SC2206  # EXTRA is a list of words on purpose
ARGS+=(${EXTRA:-})
$HETT train --agent hett --out "$OUT" --seed "${SEED:-0}" --threads "$THREADS" \
  --iterations "${ITERS:-5}" --episodes-per-iter "${EPISODES:-64}" --steps-per-iter "${STEPS:-60}" \
  --batch-size 8 --lr 5e-4 --val-split val_unseen --val-episodes "${VAL:-96}" \
  --goal-warmup "${WARMUP:-600}" --goal-aux "${AUX:-16}" --ema "${EMA:-0.98}" "${ARGS[@]}"
# 3. the stop threshold on the whole val_unseen split (one run, every threshold; the one-SE rule)
TUNE_ARGS=("${DATA_ARGS[@]}")
if [[ " ${EXTRA:-} " == *" --original "* ]]; then TUNE_ARGS+=(--original); fi
if [[ "${INSTALL:-1}" == 1 ]]; then TUNE_ARGS+=(--install hett_uav/assets/hett_default.safetensors); fi
exec $HETT tune-stop --checkpoint "$OUT/best.safetensors" --split val_unseen --threads "$THREADS" \
  --json "$OUT/tune_stop.val_unseen.json" --no-progress "${TUNE_ARGS[@]}"
