#!/usr/bin/env bash
# Trains the shipped F_est recipe (fusionmapping/configs/recipe/common.args + fused.args: ImageNet MobileNetV2,
# LiDAR term, supervised confidence prior, colour jitter and flips, the mean of the weights) at
# 192x640 from the development pack (scripts/pack_development.sh: the four real development drives
# plus the synthetic sequence at weight 0.5) in one run, on one GPU; NPROC=N GPUs run it under
# torchrun (--batch-size is per process, so N GPUs train N times the batch).
#
#   OUT=/tmp/gpu-run bash scripts/train_gpu.sh                 # one GPU, sized to the time budget
#   NPROC=4 OUT=/tmp/gpu-run bash scripts/train_gpu.sh         # four GPUs on this machine
#   STEPS=2 DEVICE=cpu OUT=/tmp/cpu-run bash scripts/train_gpu.sh   # the tests' CPU run
#
# Sizing: without STEPS, a probe of PROBE_STEPS steps measures this machine's steps/s (DataLoader
# workers, GPU warm-up and all, so it errs low) and the run takes the steps that fit in BUDGET_S
# seconds of training (default 390 s: with the probe, start-up, checkpoints and export the whole
# script stays under 9 minutes), at most MAX_STEPS. Everything is written under $OUT:
#   $OUT/depth-<fusion>/config.json, run.json       the run's resolved config and what it did
#   $OUT/depth-<fusion>/checkpoints/last.pt         weights, optimiser state, step (resumable)
#   $OUT/depth-<fusion>/checkpoints/average.pt      the mean of the weights (what the recipe ships)
#   $OUT/export/depth_<fusion>.pt                    that mean in shipped form (fp16, confidence offset)
#   $OUT/train-depth-<fusion>.log, $OUT/train_gpu.json   the log; steps, rates, times, pack, device
# Needs only torch, numpy, OpenCV, tyro and tqdm (no kiss-icp, no data, no registry): the pack holds
# the poses, and the ImageNet weights come from $PACKS/mobilenetv2_imagenet.pt when it is there.
set -euo pipefail
cd "$(dirname "$0")/.."
t_start=$(date +%s)
if [ -n "${PYTHON:-}" ]; then PY=$PYTHON; elif [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}      # runs from the checkout, installed or not
CACHE=${FM_CACHE_DIR:-$HOME/.cache/fusionmapping}
export FM_PACKS=${PACKS:-$CACHE/packs-192x640}           # sources.txt names the packs through $FM_PACKS
OUT=${OUT:-$CACHE/train-gpu}
FUSION=${FUSION:-ef2}
HEIGHT=${HEIGHT:-192}
WIDTH=${WIDTH:-640}
NPROC=${NPROC:-1}
WORKERS=${WORKERS:-6}                 # DataLoader workers per process
DEVICE=${DEVICE:-auto}
BUDGET_S=${BUDGET_S:-390}
PROBE_STEPS=${PROBE_STEPS:-40}
MAX_STEPS=${MAX_STEPS:-20000}
AVERAGE_EVERY=${AVERAGE_EVERY:-}      # empty: the recipe's --average-every (the mean from its first snapshot on)
RECIPE=fusionmapping/configs/recipe
[ -f "$FM_PACKS/sources.txt" ] || { echo "no development pack at $FM_PACKS/sources.txt: run scripts/pack_development.sh (or set PACKS)" >&2; exit 2; }
args() { sed 's/#.*//' "$RECIPE/$1" | xargs; }    # a recipe file's flags
own=$(args fused.args); [ "$FUSION" = none ] && own=$(args none.args)
init=(); [ -f "$FM_PACKS/mobilenetv2_imagenet.pt" ] && init=(--encoder-weights "$FM_PACKS/mobilenetv2_imagenet.pt")
if [ "$NPROC" -gt 1 ]; then
  launch=("$PY" -m torch.distributed.run --standalone --nproc-per-node "$NPROC" -m fusionmapping.cli train-depth)
else
  launch=("$PY" -m fusionmapping.cli train-depth)
fi
train() {  # $1 = steps, $2 = run folder, then extra flags; later flags override the recipe's
  local steps=$1 run=$2; shift 2
  # shellcheck disable=SC2046,SC2086
  "${launch[@]}" $(args common.args) $own "${init[@]}" --fusion "$FUSION" --height "$HEIGHT" --width "$WIDTH" \
      --sources-file "$FM_PACKS/sources.txt" --num-workers "$WORKERS" --device "$DEVICE" \
      --steps "$steps" --run-dir "$run" "$@"
}
mkdir -p "$OUT"
rate=null
if [ -z "${STEPS:-}" ]; then
  probe=$(mktemp -d)
  train "$PROBE_STEPS" "$probe/run" --no-cost-probe --average-every 0 --checkpoint-every "$PROBE_STEPS" \
      > "$OUT/probe.log" 2>&1 || { tail -n 20 "$OUT/probe.log" >&2; exit 1; }
  rate=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['steps_per_s'])" "$probe/run/run.json")
  rm -rf "$probe"
  # the steps that fit, in hundreds once there are more than a hundred (at least one step)
  STEPS=$("$PY" -c "import sys; r, b, m = map(float, sys.argv[1:]); n = min(int(m), int(r * b)); print(max(1, n // 100 * 100 if n >= 100 else n))" \
      "$rate" "$BUDGET_S" "$MAX_STEPS")
  echo "probe: $rate steps/s over $PROBE_STEPS steps -> $STEPS steps in ${BUDGET_S} s"
fi
run="$OUT/depth-$FUSION"
resume=(); [ -f "$run/checkpoints/last.pt" ] && resume=(--resume)      # an interrupted run continues
t_train=$(date +%s)
avg=(); [ -n "$AVERAGE_EVERY" ] && avg=(--average-every "$AVERAGE_EVERY")
train "$STEPS" "$run" --checkpoint-every 500 "${avg[@]}" "${resume[@]}" 2>&1 | tee -a "$OUT/train-depth-$FUSION.log"
t_done=$(date +%s)
# shellcheck disable=SC2046
"$PY" scripts/export_weights.py "$OUT" "$OUT/export" - $(args export.args) 2> >(grep -v '^skip:' >&2)
"$PY" - "$OUT" "$FUSION" "$STEPS" "$rate" "$BUDGET_S" "$((t_train - t_start))" "$((t_done - t_train))" \
    "$(($(date +%s) - t_start))" "$FM_PACKS" "$NPROC" <<'EOF'
import json, sys
from pathlib import Path
import torch
out, fusion, steps, rate, budget, before, training, total, packs, nproc = sys.argv[1:]
run = json.loads((Path(out) / f"depth-{fusion}" / "run.json").read_text())
pack_bytes = sum(p.stat().st_size for p in Path(packs).rglob("*") if p.is_file())
summary = {"fusion": fusion, "steps": int(steps), "probe_steps_per_s": None if rate == "null" else float(rate),
           "budget_s": float(budget), "seconds_before_training": int(before), "seconds_training": int(training),
           "seconds_total": int(total), "processes": int(nproc), "run": run, "pack": packs,
           "pack_mib": round(pack_bytes / 2**20, 2),
           "device_name": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"}
(Path(out) / "train_gpu.json").write_text(json.dumps(summary, indent=2) + "\n")
print(json.dumps({k: summary[k] for k in ("fusion", "steps", "seconds_total", "device_name", "pack_mib")}))
EOF
