#!/usr/bin/env bash
# Trains the shipped checkpoints in fusionmapping/weights/ with the project's own commands.
# CPU run (no GPU was lent): reduced resolution 96x320, ResNet-18 at width 0.5, short schedules.
#   bash scripts/train_weights.sh            # everything: data, 4 depth variants, F_refine, export
# Existing runs resume, so the shipped weights (session 5) are three passes: 300 steps, then continued
# to 2400 and to 3600, F_refine trained anew behind each pass's ef2:
#   bash scripts/train_weights.sh && STEPS=2400 REFINE_RUN=refine-ef2-2400 REFINE_STEPS=3000 bash scripts/train_weights.sh \
#     && STEPS=3600 REFINE_RUN=refine-ef2-3600 REFINE_STEPS=3000 bash scripts/train_weights.sh
# Data: synthetic urban, seed 1 (200 frames) for training; seed 2 (60 frames) is held out for eval.
set -euo pipefail
cd "$(dirname "$0")/.."
FM=.venv/bin/fusionmapping
WORK=${WORK:-${FM_CACHE_DIR:-$HOME/.cache/fusionmapping}/train-weights}
STEPS=${STEPS:-300}
COMMON=(--steps "$STEPS" --batch-size 4 --lr 2e-4 --width-mult 0.5 --height 96 --width 320
        --poses odometry --checkpoint-every 100 --seed 0 --threads 1 --no-progress)
mkdir -p "$WORK"
[ -d "$WORK/urban_s1/sequences/00" ] || $FM synth --scene urban --frames 200 --seed 1 --out "$WORK/urban_s1"
[ -d "$WORK/urban_s2/sequences/00" ] || $FM synth --scene urban --frames 60 --seed 2 --out "$WORK/urban_s2"
# odometry once (cached), so the parallel runs below do not both compute it
$FM odometry --data-root "$WORK/urban_s1" --sequence 00 --json > "$WORK/odometry_s1.json"

train() {  # $1 = fusion variant; an interrupted run resumes from its last checkpoint
  local resume=(); [ -f "$WORK/depth-$1/checkpoints/last.pt" ] && resume=(--resume)
  $FM train-depth "${COMMON[@]}" --fusion "$1" --data-root "$WORK/urban_s1" --sequence 00 \
      --run-dir "$WORK/depth-$1" "${resume[@]}" >> "$WORK/depth-$1.log" 2>&1
}
# two at a time, one thread each (2 cores)
train none & train ef2 & wait
train ef1 & train ef3 & wait
echo "depth variants trained in $WORK"

# F_refine on the frozen ef2 network, supervised by Map_t (5 scans, kiss-icp poses)
REFINE_RUN=${REFINE_RUN:-refine-ef2}
read -r -a REFINE_ARGS <<< "${REFINE_ARGS:-}"   # extra train-refine flags, e.g. REFINE_ARGS="--coverage-weight 1"
resume=(); [ -f "$WORK/$REFINE_RUN/checkpoints/last.pt" ] && resume=(--resume)
$FM train-refine --depth-ckpt "$WORK/depth-ef2/checkpoints/last.pt" --data-root "$WORK/urban_s1" --sequence 00 \
    --poses odometry --steps "${REFINE_STEPS:-600}" --threads 2 --no-progress --run-dir "$WORK/$REFINE_RUN" \
    "${REFINE_ARGS[@]}" "${resume[@]}" >> "$WORK/$REFINE_RUN.log" 2>&1
echo "F_refine trained in $WORK/$REFINE_RUN"

# ship: weights only (no optimizer state), stored as float16
.venv/bin/python scripts/export_weights.py "$WORK" fusionmapping/weights "$REFINE_RUN"
