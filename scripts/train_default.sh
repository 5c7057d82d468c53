#!/usr/bin/env bash
# The default model's recipe (models/MODEL_CARD.md, docs/training.md), one
# resumable command: run it again and it continues from out/train_default/*/last
# (a finished stage returns at once).
#
#   start   the simulator-trained edge-scale model this one was fine-tuned from,
#           taken from the git history (commit 0f44e88, runs/edge_s12_scale_A/final;
#           its own recipe is in that commit's scripts/train_default.sh)
#   real    stage II (all but the confidence branch) on 30% real clips (7-Scenes
#           frames 0-799, TartanAir office; fitted to the input as the SDK fits
#           frames; strides 1-4 of each recording's own frames) and 70% simulated
#           clips (recorded and synthetic trajectories, varied speeds), photometric
#           augmentation on half of the clips, the simulated field of view drawn
#           from 50-95 degrees, 10% of the clips with a stop; lr 2e-5; 2400 steps
#   blend   0.5 x start + 0.5 x real in weight space (abot-edge blend; WiSE-FT): alpha
#           chosen on validation (the simulated validation seeds within 10% of the
#           start's, the best real 7-Scenes validation; docs/training_log.md)
#   check   abot-edge validate on the real splits (7-Scenes 800-999 never trained on,
#           the EuRoC still camera never trained on) -> the package's metric check
#   export  the package with its map threshold, filter constant and metric check
#
# Needs the real excerpts (DATA, default ../shared/data/real; their README says
# what they are and their licences). THREADS (default 1) per run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
T="${THREADS:-1}"
DATA="${DATA:-../shared/data/real}"
OUT="${OUT:-out/train_default}"
START_COMMIT=0f44e88
START="$OUT/start/ema.safetensors"
for d in sevenscenes tartanair_189 euroc_v101; do
  [ -d "$DATA/$d" ] || { echo "abot-edge: $DATA/$d missing (set DATA=... to the real excerpts)" >&2; exit 1; }
done
mkdir -p "$OUT/start"
if [ ! -f "$START" ]; then
  git cat-file -e "$START_COMMIT" 2>/dev/null || {
    echo "abot-edge: commit $START_COMMIT (the starting checkpoint) is not in this clone's history; clone without --depth" >&2
    exit 1
  }
  git show "$START_COMMIT:runs/edge_s12_scale_A/final/ema.safetensors" > "$START.tmp" && mv "$START.tmp" "$START"
fi

OMP_NUM_THREADS="$T" .venv/bin/abot-edge train --config edge-scale --threads "$T" --ckpt-every 100 \
  --stage II --steps 2400 --warmup 50 --clip-len 10 --sim-fps 15 --interval 1,2 --w-len 0.2 --w-len-rel 3.0 \
  --units metric --ema 0.99 --mix with-real-varied --data sim:1300000 --init "$START" \
  --real "$DATA/sevenscenes@0:800" --real "$DATA/tartanair_189" --real-share 0.3 --real-interval 1,4 \
  --augment 0.5 --fov 50,95 --hold 0.1 --lr 2e-5 --lr-refiner 2e-5 --out "$OUT/real"

CKPT="$OUT/blend/ema.safetensors"
[ -f "$CKPT" ] || .venv/bin/abot-edge blend "$START" "$OUT/real/last/ema.safetensors" --alpha 0.5 --out "$CKPT"
.venv/bin/abot-edge export --checkpoint "$CKPT" --step-smooth 1.0 --map-conf 0.2 --out "$OUT/candidate"
.venv/bin/abot-edge validate --model "$OUT/candidate" \
  --recording "sevenscenes_val=$DATA/sevenscenes@800:1000" --recording "euroc_still=$DATA/euroc_v101" \
  --recording "tartanair=$DATA/tartanair_189" --recording "sevenscenes_train=$DATA/sevenscenes@0:800" \
  --out "$OUT/validation_real.json" > /dev/null
.venv/bin/abot-edge export --checkpoint "$CKPT" --step-smooth 1.0 --map-conf 0.2 \
  --metric-check "$OUT/validation_real.json" --out "$OUT/default"
echo "abot-edge: the package is $OUT/default (checkpoint $CKPT); to ship it: copy both to models/default{,.safetensors}"
