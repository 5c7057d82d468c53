#!/usr/bin/env bash
# The ablation ladder of models/MODEL_CARD.md: export each rung's EMA
# checkpoint, then the held-out table for each (and the last rung once more
# without its refiner). Usage: scripts/ladder.sh OUT_DIR NAME=CKPT_DIR [NAME=CKPT_DIR ...]
# e.g. scripts/ladder.sh runs/ablation adjacent=runs/edge_ft_adj composed=runs/edge_ft_comp refiner=runs/edge_stage2
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
out="$1"; shift
frames="${FRAMES:-150}"; seeds="${SEEDS:-2}"
mkdir -p "$out"
last=""
for spec in "$@"; do
  name="${spec%%=*}"; ckpt="${spec#*=}"
  pkg="$out/pkg_$name"
  [ -f "$pkg/manifest.json" ] || .venv/bin/abot-edge export --checkpoint "$ckpt/last/ema.safetensors" --out "$pkg" >/dev/null
  echo "[ladder] $name: held-out ($seeds seeds x 5 sequences x $frames frames)" >&2
  .venv/bin/abot-edge heldout --model "$pkg" --frames "$frames" --seeds "$seeds" --out "$out/heldout_$name.json" >/dev/null
  last="$name"
done
if [ -n "$last" ]; then
  .venv/bin/abot-edge heldout --model "$out/pkg_$last" --frames "$frames" --seeds "$seeds" --no-vo --no-refiner \
    --out "$out/heldout_${last}_refiner_off.json" >/dev/null
fi
.venv/bin/python - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
print("| rung | ATE | RPE_t | RPE_r |\n|---|---|---|---|")
for f in sorted(out.glob("heldout_*.json"), key=lambda p: p.stat().st_mtime):
    m = json.loads(f.read_text())["mean"]
    print(f"| {f.stem[8:]} | {m['model']['ate_rmse']:.3f} | {m['model']['rpe_t']:.4f} | {m['model']['rpe_r']:.2f} |")
m = json.loads(sorted(out.glob("heldout_*.json"), key=lambda p: p.stat().st_mtime)[0].read_text())["mean"]
for k in ("constant_velocity", "classical_vo"):
    if k in m:
        print(f"| {k} | {m[k]['ate_rmse']:.3f} | {m[k]['rpe_t']:.4f} | {m[k]['rpe_r']:.2f} |")
PY
