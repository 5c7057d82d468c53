#!/usr/bin/env bash
# The edge-corr candidate (models/MODEL_CARD.md, "Session 5"), as run on this
# project's 2-core CPU machine; every stage resumable (run again to continue).
#   CP   edge-coarse stage P at 15 fps (session 4)
#   CI   edge-coarse stage I metric, stopped at 1900 of a 3600-step schedule
#   XP   grown into edge-corr (--extend: the correlation stem, zero projection) + stage P, 600 steps
#   XI   stage I metric, adjacent loss, 1800 steps
#   XII  stage II: fresh refiner, composition loss
#   XD   stage II on street drives only (the drive fine-tune: drives RPE_t 0.30 -> 0.03-0.04)
#   XM   stage II on the synthetic mix with 3x the drives (runs/edge_corr_mixed: committed)
# CP..XII ran before the simulator's drive fix (session 5); a re-run now sees the fixed drives.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
T="${THREADS:-2}"
train() { OMP_NUM_THREADS="$T" .venv/bin/abot-edge train --threads "$T" --ckpt-every 50 "$@"; }
clip=(--clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05)

train --config edge-coarse --stage P --steps 2400 --stop-at 800 --lr 5e-4 --warmup 100 --data sim:500000 \
  --out runs/edge_coarse_motion
train --config edge-coarse --stage I --steps 3600 --stop-at 1900 --lr 3e-4 --warmup 100 "${clip[@]}" --adjacent-only \
  --units metric --data sim:660000 --init runs/edge_coarse_motion/last/model.safetensors --out runs/edge_coarse_metric_I
train --config edge-corr --extend --stage P --steps 600 --lr 3e-4 --warmup 50 --sim-fps 15 --interval 1,2 \
  --data sim:700000 --init runs/edge_coarse_metric_I/last/model.safetensors --out runs/edge_corr_P
train --config edge-corr --stage I --steps 1800 --lr 2e-4 --warmup 50 "${clip[@]}" --adjacent-only --units metric \
  --data sim:720000 --init runs/edge_corr_P/last/model.safetensors --out runs/edge_corr_I
train --config edge-corr --stage II --steps 500 --lr 4e-5 --warmup 30 "${clip[@]}" --ema 0.99 --data sim:760000 \
  --init runs/edge_corr_I/last/model.safetensors --reinit refiner --out runs/edge_corr_II
train --config edge-corr --stage II --steps 400 --lr 1e-4 --warmup 20 "${clip[@]}" --ema 0.99 --mix drives \
  --data sim:800000 --init runs/edge_corr_II/last/model.safetensors --out runs/edge_corr_drives
train --config edge-corr --stage II --steps 600 --lr 6e-5 --warmup 20 "${clip[@]}" --ema 0.99 --mix drive-heavy \
  --data sim:820000 --init runs/edge_corr_drives/last/model.safetensors --out runs/edge_corr_mixed
