#!/usr/bin/env bash
# Train the shipped default HETT checkpoint on the built-in synthetic city and install it as
# hett_uav/assets/hett_default.safetensors (+ .json). The one documented command for it:
#
#     bash scripts/train_default.sh
#
# Budget: at most an hour on 2 CPU cores (the default CPU network; frozen, BN-calibrated Darknet
# features are cached per visited state, see hett_uav/policy/train.py). Recipe: a goal warm-up of the
# coarse stage on translated copies of the training problems, then DAgger iterations (teacher-forced +
# student rollouts, teacher relabelling) whose every step also keeps the goal loss on translated
# problems (--goal-aux); rollouts, validation and the kept weights use a moving average of the weights
# (--ema); the best iteration on val_unseen SR is kept with its tuned stop threshold.
# Environment overrides: OUT (run folder), THREADS, SEED, DATA (a CityNav root instead of the built-in
# city), the recipe sizes WARMUP, AUX, EMA, ITERS, EPISODES, STEPS, VAL, and for the ablation rows of
# scripts/run_ablations.sh (same recipe): EXTRA (more `hett-uav train` arguments) and INSTALL=0.
set -euo pipefail
cd "$(dirname "$0")/.."
HETT=${HETT:-hett-uav}
OUT=${OUT:-runs/hett_default}
ARGS=()
if [[ -n "${DATA:-}" ]]; then ARGS+=(--data "$DATA"); fi
if [[ "${INSTALL:-1}" == 1 ]]; then ARGS+=(--install hett_uav/assets/hett_default.safetensors); fi
# shellcheck disable=SC2206  # EXTRA is a list of words on purpose
ARGS+=(${EXTRA:-})
exec $HETT train --agent hett --out "$OUT" --seed "${SEED:-0}" --threads "${THREADS:-2}" \
  --iterations "${ITERS:-5}" --episodes-per-iter "${EPISODES:-64}" --steps-per-iter "${STEPS:-60}" \
  --batch-size 8 --lr 5e-4 --val-split val_unseen --val-episodes "${VAL:-96}" \
  --goal-warmup "${WARMUP:-600}" --goal-aux "${AUX:-16}" --ema "${EMA:-0.98}" "${ARGS[@]}"
