#!/usr/bin/env bash
# Train the ablation and baseline rows, evaluate every row of docs/results.md, regenerate it.
#
#     bash scripts/run_ablations.sh            # everything (trains, then evaluates, then make_results)
#     STAGE=eval bash scripts/run_ablations.sh # only re-evaluate existing checkpoints
#     TRAIN_DEFAULT=1 bash scripts/run_ablations.sh  # also (re)train the shipped default first
#     ROWS="abl_g3 mgp" STAGE=train bash scripts/run_ablations.sh  # only these training rows
#
# The full-HETT row of every table is the shipped default (scripts/train_default.sh; HETT_CKPT to
# override). The ablation rows (abl_*) are trained by the very same script and recipe with one change
# each (EXTRA), so each row differs from the default in its ablated component only. The baselines use a
# smaller recipe, set by ITERS, EPISODES, STEPS, VAL, WARMUP. EVAL_EPISODES evaluates a seeded subset of
# each split (empty = whole splits), SUB_EVAL_EPISODES a smaller one for the 500-action Seq2Seq / CMA;
# JOBS runs that many trainings / evaluations at once with THREADS torch threads each. VIEW_PATH (a trained
# view path, e.g. `hett-uav train-viewpath`'s, or one taken from the shipped default) is phase 1 of every
# ablation row but abl_original, which trains its own on the original annotations.
set -euo pipefail
cd "$(dirname "$0")/.."
HETT=${HETT:-hett-uav}
RUNS=${RUNS:-runs}
EVALS=${EVALS:-$RUNS/evals}
JOBS=${JOBS:-2}
THREADS=${THREADS:-1}
STAGE=${STAGE:-all}
HETT_CKPT=${HETT_CKPT:-hett_uav/assets/hett_default.safetensors}
DATA_ARGS=()
if [[ -n "${DATA:-}" ]]; then DATA_ARGS=(--data "$DATA"); fi
EVAL_ARGS=(--batch-size 16 --threads "$THREADS" --no-progress)
if [[ -n "${EVAL_EPISODES:-}" ]]; then EVAL_ARGS+=(--episodes "$EVAL_EPISODES"); fi
SUB_ARGS=("${EVAL_ARGS[@]}")  # ablation rows and the 500-action Seq2Seq / CMA
if [[ -n "${SUB_EVAL_EPISODES:-}" ]]; then SUB_ARGS=(--batch-size 16 --threads "$THREADS" --no-progress --episodes "$SUB_EVAL_EPISODES"); fi
RECIPE=(--iterations "${ITERS:-2}" --episodes-per-iter "${EPISODES:-48}" --steps-per-iter "${STEPS:-40}"
        --batch-size 8 --val-episodes "${VAL:-32}" --no-progress)
mkdir -p "$RUNS" "$EVALS"

# row | training arguments
HETT_ROWS=(  # row | what differs from the default recipe (scripts/train_default.sh)
  "abl_g0|--model history_grid=0"
  "abl_g3|--model history_grid=3"
  "abl_g7|--model history_grid=7"
  "abl_s1|--model two_stage=false"
  "abl_s1_g0|--model two_stage=false --model history_grid=0"
  "abl_original|--original"
)
TRAIN_ROWS=(  # row | training arguments (baselines, smaller recipe)
  "mgp|--agent mgp --threads $THREADS --goal-warmup ${WARMUP:-300} --lr 1e-3 --iterations $((${ITERS:-2} + 1))"
  "mgp_original|--agent mgp --threads $THREADS --goal-warmup ${WARMUP:-300} --lr 1e-3 --original --iterations $((${ITERS:-2} + 1))"
  "seq2seq|--agent seq2seq --threads $THREADS --lr 1e-3 --iterations $((${ITERS:-2} + 1))"
  "cma|--agent cma --threads $THREADS --lr 1e-3 --iterations $((${ITERS:-2} + 1))"
)
# (the baselines' first iteration is pure teacher forcing, so they get one more: as many DAgger rounds)

run_jobs() {  # run the commands on stdin, JOBS at a time (a new one as soon as any ends); fail if any failed
  local failed=0 running=0 cmd
  while IFS= read -r cmd; do
    bash -c "$cmd" &
    running=$((running + 1))
    if (( running >= JOBS )); then wait -n || failed=1; running=$((running - 1)); fi
  done
  while (( running > 0 )); do wait -n || failed=1; running=$((running - 1)); done
  return $failed
}

if [[ "$STAGE" == all || "$STAGE" == train ]]; then
  {
    if [[ "${TRAIN_DEFAULT:-0}" == 1 ]]; then  # the shipped default too, in the same queue
      echo "env -u WARMUP -u ITERS -u EPISODES -u STEPS -u VAL OUT=$RUNS/hett_default THREADS=$THREADS bash scripts/train_default.sh > $RUNS/hett_default.log 2>&1 && echo trained hett_default"
    fi
    for entry in "${HETT_ROWS[@]}"; do
      row=${entry%%|*}; args=${entry#*|}
      if [[ -n "${ROWS:-}" && " $ROWS " != *" $row "* ]]; then continue; fi
      unset_vp=""  # the original-annotation row trains its own view path on them (train_default.sh)
      if [[ $row == abl_original ]]; then unset_vp="-u VIEW_PATH"; fi
      echo "env -u WARMUP -u ITERS -u EPISODES -u STEPS -u VAL $unset_vp OUT=$RUNS/$row THREADS=$THREADS INSTALL=0 EXTRA='--no-progress $args' bash scripts/train_default.sh > $RUNS/$row.log 2>&1 && echo trained $row"
    done
    for entry in "${TRAIN_ROWS[@]}"; do
      row=${entry%%|*}; args=${entry#*|}
      if [[ -n "${ROWS:-}" && " $ROWS " != *" $row "* ]]; then continue; fi
      echo "$HETT train ${RECIPE[*]} $args ${DATA_ARGS[*]} --out $RUNS/$row > $RUNS/$row.log 2>&1 && echo trained $row"
    done
  } | run_jobs || echo "run_ablations: some trainings failed (see $RUNS/*.log)" >&2
fi

if [[ "$STAGE" == all || "$STAGE" == eval ]]; then
  {
    for split in val_seen val_unseen test_unseen; do
      echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent hett --checkpoint $HETT_CKPT ${EVAL_ARGS[*]} --json $EVALS/hett.$split.json > /dev/null"
      for agent in random human oracle; do
        echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent $agent ${EVAL_ARGS[*]} --json $EVALS/$agent.$split.json > /dev/null"
      done
      echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent mgp --checkpoint $RUNS/mgp/best.safetensors ${EVAL_ARGS[*]} --json $EVALS/mgp.$split.json > /dev/null"
      for agent in seq2seq cma; do
        echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent $agent --checkpoint $RUNS/$agent/best.safetensors ${SUB_ARGS[*]} --json $EVALS/$agent.$split.json > /dev/null"
      done
    done
    for split in val_seen val_unseen test_unseen; do
      for row in abl_g0 abl_g3 abl_g7 abl_s1 abl_s1_g0; do
        echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent hett --checkpoint $RUNS/$row/best.safetensors ${EVAL_ARGS[*]} --json $EVALS/$row.$split.json > /dev/null"
      done
      echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent hett --original --checkpoint $RUNS/abl_original/best.safetensors ${EVAL_ARGS[*]} --json $EVALS/abl_original.$split.json > /dev/null"
      echo "$HETT eval ${DATA_ARGS[*]} --split $split --agent mgp --original --checkpoint $RUNS/mgp_original/best.safetensors ${EVAL_ARGS[*]} --json $EVALS/mgp_original.$split.json > /dev/null"
    done
  } | run_jobs || echo "run_ablations: some evaluations failed; their rows stay empty" >&2
fi

if [[ "$STAGE" == all || "$STAGE" == eval || "$STAGE" == results ]]; then
  ${PYTHON:-python3} scripts/make_results.py --evals "$EVALS" --out docs/results.md --summaries-to docs/results/evals
fi
