#!/usr/bin/env bash
# The GPU check, one command for a machine with an NVIDIA GPU (onnxruntime-gpu,
# the gpu extra): export the CONFIG preset (random weights) at PRECISION,
# check the package against the PyTorch reference through PROVIDER, and
# benchmark it on the paper's protocol (a 300-frame stream, the KV ring of
# the last 11 frames; the paper: 24.45 FPS, 6.71 GB on KITTI-02, H100).
# Writes OUT/{export,verify,bench,gpu}.json; exits non-zero when verify fails.
#
#   scripts/gpu_check.sh                                  # large, fp16, cuda
#   CONFIG=tiny PRECISION=fp32 PROVIDER=cpu FRAMES=20 scripts/gpu_check.sh   # a dry run on a CPU
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
CONFIG="${CONFIG:-large}"
PRECISION="${PRECISION:-fp16}"
PROVIDER="${PROVIDER:-cuda}"
FRAMES="${FRAMES:-300}"
OUT="${OUT:-out/gpu_check}"
ABOT="${ABOT:-.venv/bin/abot-edge}"
mkdir -p "$OUT"
gpu_mem() {  # used GPU memory in MiB (nothing without nvidia-smi)
  command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | head -1 || echo null
}
echo "gpu_check: export $CONFIG $PRECISION" >&2
"$ABOT" export --config "$CONFIG" --random-init --precision "$PRECISION" --out "$OUT/pkg" > "$OUT/export.json"
echo "gpu_check: verify on $PROVIDER" >&2
rc=0
"$ABOT" verify "$OUT/pkg" --provider "$PROVIDER" --frames 24 > "$OUT/verify.json" || rc=$?
before=$(gpu_mem)
echo "gpu_check: bench on $PROVIDER ($FRAMES frames)" >&2
"$ABOT" bench --model "$OUT/pkg" --provider "$PROVIDER" --frames "$FRAMES" --no-torch --out "$OUT/bench.json" > /dev/null &
pid=$!
peak=$before
while kill -0 "$pid" 2>/dev/null; do  # sample the GPU's memory while the bench runs
  m=$(gpu_mem)
  [ "$m" != null ] && [ "$peak" != null ] && [ "$m" -gt "$peak" ] && peak=$m
  sleep 0.5
done
wait "$pid"
printf '{"gpu_memory_mib_before": %s, "gpu_memory_mib_peak": %s, "nvidia_smi": "%s"}\n' "$before" "$peak" \
  "$(command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | head -1)" > "$OUT/gpu.json"
"${PYTHON:-.venv/bin/python}" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
v, b, g = (json.load(open(f"{out}/{n}.json")) for n in ("verify", "bench", "gpu"))
print(json.dumps({"verify_ok": v["ok"], "max_abs_error": v["max_abs_error"], "fps": b["fps"],
                  "provider": b.get("provider_active", b.get("provider")), "peak_memory_mb": b.get("peak_memory_mb"), **g}, indent=2))
PY
exit "$rc"
