#!/usr/bin/env bash
# The evaluation tables of fusionmapping/weights/README.md for the checkpoints in a weights folder:
# markdown (NAME.md) and JSON (NAME.json) per data set, into OUT.
#
#   bash scripts/eval_weights.sh [WEIGHTS_DIR [OUT]]     # default: the shipped weights, into eval-weights/
#
#   raw_eval   real raw drive_unknown frames 50-77 (evaluation only), 2D + 3D
#   object     the three real object frames (evaluation only; no Map_t, 2D only)
#   drive0001  the five frames of drive 0001 (evaluation only), against the projected LiDAR and
#              KITTI's annotated depth (no Map_t, 2D only)
#   synth_s2   synthetic seed 2 frames 20-35 (held out), made by scripts/train_weights.sh
# Every training choice was made on scripts/lodo.py's leave-one-drive-out table, not on these.
# Set FM_KITTI_REAL (default ../shared/kitti-real) and WORK (scripts/train_weights.sh's folder, for
# the synthetic held-out sequence). Two evaluations run at a time, one thread each.
set -uo pipefail
cd "$(dirname "$0")/.."
FM=.venv/bin/fusionmapping
WEIGHTS=${1:-fusionmapping/weights}
OUT=${2:-eval-weights}
KITTI_REAL=${FM_KITTI_REAL:-$(cd .. && pwd)/shared/kitti-real}
WORK=${WORK:-${FM_CACHE_DIR:-$HOME/.cache/fusionmapping}/train-weights-real}
DRIVE=2011_09_26_drive_unknown_sync
mkdir -p "$OUT"
ev() {  # NAME, then the eval options
  local name=$1; shift
  $FM eval "$@" --weights-dir "$WEIGHTS" --threads 1 --no-progress --output "$OUT/$name.json" \
      > "$OUT/$name.md" 2> "$OUT/$name.err" || echo "$name failed: see $OUT/$name.err" >&2
}
ev raw_eval --data-root "$KITTI_REAL/raw" --sequence $DRIVE --frames 50:78 &
ev object --data-root "$KITTI_REAL/object" --sequence object --no-emd &
wait
[ -d "$WORK/urban_s2/sequences/00" ] && ev synth_s2 --data-root "$WORK/urban_s2" --sequence 00 --frames 20:36 &
ev drive0001 --data-root "$KITTI_REAL/raw" --sequence 2011_09_26_drive_0001_sync --depth-gt-root "$KITTI_REAL/depth" --no-emd &
wait
echo "tables in $OUT"
