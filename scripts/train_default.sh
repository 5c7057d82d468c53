#!/usr/bin/env bash
# The default model's recipe (models/MODEL_CARD.md), as run on this project's
# 2-core CPU machine. Every stage is resumable: run the script again and each
# stage continues from its own runs/*/last checkpoint (a finished one returns at once).
#   P    motion pretraining of the early-fusion encoder (simulator flow + pose probes), 15 fps
#   P45  the same at 45 fps: a third of the motion per frame (the horizontal motion is learned here)
#   I    the paper's stage I from P45's raw encoder, adjacent-pair pose loss, 30 fps with strides 1-2,
#        P's probes kept as an auxiliary loss
#   II   the refiner (fresh, zero residual) + the rest at a lower rate, full composition loss
#   IM   stage I again from II's EMA with metric outputs (--units metric: metres, losses in the clip unit),
#        stopped at 1050 of a 1500-step schedule and resumed to the end (the same as one run to 1500)
#   IIM  stage II on IM's raw weights: fresh refiner, composition loss
#   IIIM stage III on IIM's EMA: the confidence branch only (session 6)
#   IIIa the same with the per-frame aligned confidence target (session 8's default)
#   S10  IM, IIM and IIIa once more, the same commands on today's simulator (session 4's metric stages
#        trained on drives that ran off the edge of the world; session 5 fixed that): the shipped default
# THREADS (default 2) per run; the stop steps are those of the shipped model.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
T="${THREADS:-2}"
I_STOP="${I_STOP:-2150}"
train() { OMP_NUM_THREADS="$T" .venv/bin/abot-edge train --config edge --threads "$T" --ckpt-every 50 "$@"; }

train --stage P --steps 2400 --stop-at 400 --lr 5e-4 --warmup 100 --data sim:500000 --out runs/edge_motion
train --stage P --steps 1500 --stop-at 350 --lr 5e-4 --warmup 50 --data sim:900000 --sim-fps 45 --interval 1,1 \
  --init runs/edge_motion/last --out runs/edge_motion_fps45
train --stage I --steps 3600 --stop-at "$I_STOP" --lr 3e-4 --warmup 100 --clip-len 10 --sim-fps 30 --interval 1,2 \
  --w-flow 0.05 --adjacent-only --data sim:950000 --init runs/edge_motion_fps45/last/model.safetensors \
  --out runs/edge_p45_adj
train --stage II --steps 400 --lr 4e-5 --warmup 30 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --ema 0.99 --data sim:980000 --init runs/edge_p45_adj/last/model.safetensors --reinit refiner --out runs/edge_p45_II
# runs/edge_p45_II/final (committed) is that run's finished last/: the relative-unit default of session 3
[ -d runs/edge_p45_II/final ] || cp -r runs/edge_p45_II/last runs/edge_p45_II/final
train --stage I --steps 1500 --lr 1.5e-4 --warmup 50 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --adjacent-only --units metric --data sim:600000 --init runs/edge_p45_II/final/ema.safetensors --out runs/edge_metric_I
train --stage II --steps 500 --lr 4e-5 --warmup 30 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --ema 0.99 --data sim:640000 --init runs/edge_metric_I/last/model.safetensors --reinit refiner --out runs/edge_metric_II
[ -d runs/edge_metric_II/final ] || cp -r runs/edge_metric_II/last runs/edge_metric_II/final
# stage III (session 6): only the confidence branch trains (the pose path and
# points are bit-identical to edge_metric_II's EMA); target: relative point
# error below 0.1; 1200 steps at the deployed 15 fps, ~15 min on one thread
train --stage III --steps 1200 --lr 3e-4 --warmup 30 --clip-len 10 --sim-fps 15 --interval 1,2 --ema 0.99 \
  --mix with-real --conf-tau 0.1 --data sim:880000 --init runs/edge_metric_II/final/ema.safetensors \
  --out runs/edge_metric_III
[ -d runs/edge_metric_III/final ] || cp -r runs/edge_metric_III/last runs/edge_metric_III/final
# stage III again (session 8), the shipped default: the same run with the target
# taken after one median depth scale per frame (--conf-align), as heldout scores it
train --stage III --steps 1200 --lr 3e-4 --warmup 30 --clip-len 10 --sim-fps 15 --interval 1,2 --ema 0.99 \
  --mix with-real --conf-tau 0.1 --conf-align --data sim:880000 --init runs/edge_metric_II/final/ema.safetensors \
  --out runs/edge_metric_IIIa
[ -d runs/edge_metric_IIIa/final ] || cp -r runs/edge_metric_IIIa/last runs/edge_metric_IIIa/final
# session 10, the shipped default: IM / IIM / IIIa again with the same commands on
# today's simulator (one thread each in session 10: THREADS=1). IM's raw weights are
# also the ablation ladder's adjacent-only rung (runs/ladder_s10)
train --stage I --steps 1500 --lr 1.5e-4 --warmup 50 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --adjacent-only --units metric --ema 0.999 --data sim:600000 --init runs/edge_p45_II/final/ema.safetensors \
  --out runs/ladder_s10_adjacent
train --stage II --steps 500 --lr 4e-5 --warmup 30 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --ema 0.99 --data sim:640000 --init runs/ladder_s10_adjacent/last/model.safetensors --reinit refiner --out runs/edge_s10_II
[ -d runs/edge_s10_II/final ] || cp -r runs/edge_s10_II/last runs/edge_s10_II/final
train --stage III --steps 1200 --lr 3e-4 --warmup 30 --clip-len 10 --sim-fps 15 --interval 1,2 --ema 0.99 \
  --mix with-real --conf-tau 0.1 --conf-align --data sim:880000 --init runs/edge_s10_II/final/ema.safetensors \
  --out runs/edge_s10_IIIa
[ -d runs/edge_s10_IIIa/final ] || cp -r runs/edge_s10_IIIa/last runs/edge_s10_IIIa/final
# sessions 10-12, the shipped default since session 12 (one thread each: THREADS=1):
# P10   stage P on varied-speed drives from S10's package (with S10 II's motion probe beside it)
# I14   stage I (adjacent, metric) on the new encoder, log step-length loss
# IIc30v stage II: fresh refiner, composition + step-length + step-consistency losses, varied drives
# real  the same losses on with-real (constant-speed drives and the recorded trajectories)
# IIIa  stage III aligned (confidence only)
# S12   edge-scale: the refiner grown by a step-length head (--extend), trained alone
#       (--refiner-only: every other tensor stays IIIa's) on with-real + varied drives
mkdir -p /tmp/p10_init
cp runs/edge_s10_IIIa/final/ema.safetensors runs/edge_s10_II/final/probe.safetensors /tmp/p10_init/
train --stage P --steps 2500 --lr 2e-4 --warmup 50 --sim-fps 30 --interval 1,4 --ema 0.999 --mix varied-heavy \
  --data sim:980000 --init /tmp/p10_init/ema.safetensors --out runs/edge_s10_P10
[ -d runs/edge_s10_P10/final ] || cp -r runs/edge_s10_P10/last runs/edge_s10_P10/final
train --stage I --steps 2000 --lr 1.5e-4 --warmup 50 --clip-len 10 --sim-fps 30 --interval 1,4 --w-flow 0.05 \
  --w-len 0.2 --adjacent-only --units metric --ema 0.999 --mix varied-heavy --data sim:620000 \
  --init runs/edge_s10_P10/final/ema.safetensors --out runs/edge_s11_I14
train --stage II --steps 1000 --lr 4e-5 --warmup 20 --clip-len 10 --sim-fps 30 --interval 1,4 --w-flow 0.05 \
  --w-len 0.2 --w-len-rel 3.0 --units metric --ema 0.99 --mix varied --data sim:670000 \
  --init runs/edge_s11_I14/last/model.safetensors --reinit refiner --out runs/edge_s11_I14_IIc30v
train --stage II --steps 800 --lr 3e-5 --warmup 20 --clip-len 10 --sim-fps 30 --interval 1,2 --w-flow 0.05 \
  --w-len 0.2 --w-len-rel 3.0 --units metric --ema 0.99 --mix with-real --data sim:680000 \
  --init runs/edge_s11_I14_IIc30v/last/ema.safetensors --out runs/edge_s11_IIc30v_real
[ -d runs/edge_s11_IIc30v_real/final ] || cp -r runs/edge_s11_IIc30v_real/last runs/edge_s11_IIc30v_real/final
train --stage III --steps 1200 --lr 3e-4 --warmup 30 --clip-len 10 --sim-fps 15 --interval 1,2 --ema 0.99 \
  --mix with-real --conf-tau 0.1 --conf-align --data sim:880000 \
  --init runs/edge_s11_IIc30v_real/final/ema.safetensors --out runs/edge_s11_IIc30v_real_IIIa
[ -d runs/edge_s11_IIc30v_real_IIIa/final ] || cp -r runs/edge_s11_IIc30v_real_IIIa/last runs/edge_s11_IIc30v_real_IIIa/final
train --config edge-scale --extend --stage II --refiner-only --steps 3000 --warmup 50 --clip-len 16 --sim-fps 15 \
  --interval 1,2 --w-len 0.2 --w-len-rel 3.0 --units metric --ema 0.99 --mix with-real-varied --data sim:910000 \
  --init runs/edge_s11_IIc30v_real_IIIa/final/ema.safetensors --out runs/edge_s12_scale_A
[ -d runs/edge_s12_scale_A/final ] || cp -r runs/edge_s12_scale_A/last runs/edge_s12_scale_A/final
