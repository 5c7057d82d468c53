#!/usr/bin/env bash
# Score a candidate checkpoint or package on the sets the model card compares
# (sessions 9-11): the published held-out table (model alone), validation
# (seed base 500), held-out and validation varied-speed drives (model alone:
# step_corr / step_slope in each row's response), recorded motion (run's
# default tracks). One JSON per set in OUT; a summary line per set.
#
#   scripts/diag/eval_candidate.sh CHECKPOINT_OR_PACKAGE OUT [SETS]
#   SETS: comma list of table,val,varied,varied_val,recorded (default: all)
set -euo pipefail
src=$1 out=$2 sets=${3:-table,val,varied,varied_val,recorded}
py=${PY:-.venv/bin/python}
cli=${CLI:-.venv/bin/abot-edge}
mkdir -p "$out"
if [[ -f $src ]]; then  # a checkpoint: export it beside the results
  "$cli" export --config "${CONFIG:-edge}" --checkpoint "$src" --out "$out/pkg" >"$out/export.log" 2>&1
  pkg=$out/pkg
else
  pkg=$src
fi
recorded=street:real:kitti00@0,street:real:kitti00@100,street:real:kitti00@200,street:real:kitti00@300,room:real:euroc_v102@0,room:real:euroc_v102@40
run_set() {  # name, heldout args...
  local name=$1
  shift
  [[ ,$sets, == *,$name,* ]] || return 0
  "$cli" heldout --model "$pkg" --frames 150 --no-vo "$@" --out "$out/$name.json" >/dev/null
  "$py" - "$out/$name.json" "$name" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
m, cv = r["mean"]["model"], r["mean"]["constant_velocity"]
f = lambda v: "n/a" if v is None else f"{v:+.2f}"
rows = " ".join(f"{x['model']['rpe_t']:.4f}" for x in r["rows"])
print(f"{sys.argv[2]:10s} model {m['ate_rmse']:.3f} / {m['rpe_t']:.4f} / {m['rpe_r']:.2f}  "
      f"cv {cv['ate_rmse']:.3f} / {cv['rpe_t']:.4f} / {cv['rpe_r']:.2f}  "
      f"step corr {f(m['response']['step_corr'])} slope {f(m['response']['step_slope'])} | RPE_t {rows}")
PY
}
run_set table --seeds 2 --track-refine off
run_set val --seeds 2 --track-refine off --seed-base 500
run_set varied --seeds 3 --track-refine off --sequences street:drive-varied
run_set varied_val --seeds 3 --track-refine off --sequences street:drive-varied --seed-base 500
run_set recorded --seeds 1 --track-refine direction --sequences "$recorded"
