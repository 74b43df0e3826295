#!/usr/bin/env bash
# Train the shipped default HETT checkpoint on the built-in synthetic city and install it as
# hett_uav/assets/hett_default.safetensors (+ .json). The one documented command for it:
#
#     bash scripts/train_default.sh
#
# Budget: at most an hour on 2 CPU cores (the default CPU network; frozen, BN-calibrated Darknet
# features are cached per visited state, see hett_uav/policy/train.py). Recipe: a goal warm-up of the
# coarse stage on translated copies of the training problems, then DAgger iterations (teacher-forced +
# student rollouts, teacher relabelling), the best iteration on val_unseen SR kept with its tuned stop
# threshold. Environment overrides: OUT (run folder), THREADS, SEED, DATA (a CityNav root instead of
# the built-in city), and the recipe sizes WARMUP, ITERS, EPISODES, STEPS, VAL.
set -euo pipefail
cd "$(dirname "$0")/.."
HETT=${HETT:-hett-uav}
OUT=${OUT:-runs/hett_default}
DATA_ARGS=()
if [[ -n "${DATA:-}" ]]; then DATA_ARGS=(--data "$DATA"); fi
exec $HETT train --agent hett "${DATA_ARGS[@]}" --out "$OUT" --seed "${SEED:-0}" --threads "${THREADS:-2}" \
  --iterations "${ITERS:-5}" --episodes-per-iter "${EPISODES:-64}" --steps-per-iter "${STEPS:-60}" \
  --batch-size 8 --lr 5e-4 --val-split val_unseen --val-episodes "${VAL:-48}" \
  --goal-warmup "${WARMUP:-600}" \
  --install hett_uav/assets/hett_default.safetensors
