#!/usr/bin/env bash
# The default model's recipe (models/MODEL_CARD.md), as run on this project's
# 2-core CPU machine. Every stage is resumable: run the script again and each
# stage continues from its own runs/*/last checkpoint (or is skipped when done).
#   P   motion pretraining of the early-fusion encoder (simulator flow + pose probes)
#   I   the paper's stage I from P's encoder, P's probes kept as an auxiliary loss
#   II  the refiner (+ the rest at a lower rate)
# THREADS (default 1) per run; the stop steps match the shipped model.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
T="${THREADS:-1}"
P_STOP="${P_STOP:-400}"
I_STOP="${I_STOP:-4000}"
II_STEPS="${II_STEPS:-400}"
train() { OMP_NUM_THREADS="$T" .venv/bin/abot-edge train --config edge --threads "$T" --ckpt-every 50 "$@"; }

train --stage P --steps 2400 --stop-at "$P_STOP" --lr 5e-4 --warmup 100 --data sim:500000 --out runs/edge_motion
train --stage I --steps 4000 --stop-at "$I_STOP" --lr 3e-4 --warmup 100 --clip-len 10 --interval 1,2 --w-flow 0.05 \
  --data sim:700000 --init runs/edge_motion/last --out runs/edge_pI_a
train --stage II --steps "$II_STEPS" --lr 4e-5 --warmup 30 --clip-len 10 --interval 1,2 --w-flow 0.05 \
  --data sim:800000 --init runs/edge_pI_a/last --out runs/edge_pII
