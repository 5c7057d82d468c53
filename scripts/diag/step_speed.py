"""Does a package's step length follow the speed? Per sequence (default: the
simulator's varied-speed drives, which accelerate, brake and stop), the
model's own step length per frame (no track refinement) against the true
one: their correlation, the least-squares slope of predicted on true (1 =
follows the speed, 0 = a constant step), the median predicted step while the
car stands still and while it moves, and the Sim(3) scale. A model whose
street step is a learned speed prior scores a correlation near 0 (session 9:
the shipped default -0.64 on drive-varied 1000001). models/MODEL_CARD.md
("Session 9", "Session 10") has the figures.

    .venv/bin/python scripts/diag/step_speed.py PACKAGE [--seeds 1000000,1000001,1000002] [--frames 150]
        [--sequences street:drive-varied] [--json OUT]
"""

import argparse
import json

import numpy as np
from abot_devices.heldout import step_response
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import evaluate
from abot_edge.se3 import relative_steps


def _f(v, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("package")
    ap.add_argument("--sequences", default="street:drive-varied", help="SCENE:TRAJECTORY,...")
    ap.add_argument("--seeds", default="1000000,1000001,1000002")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = []
    for spec in a.sequences.split(","):
        scene, traj = spec.split(":", 1)
        for seed in (int(s) for s in a.seeds.split(",")):
            cam = SimCamera(scene, traj, n_frames=a.frames, seed=seed)
            with StreamingReconstructor(a.package, pose_only=True) as rec:
                T = np.stack([rec.step(f.image, timestamp=f.t_ns * 1e-9).T_world_cam for f in cam])
            pred = np.linalg.norm(relative_steps(T)[:, :3, 3], axis=1)
            true = np.linalg.norm(relative_steps(cam.poses)[:, :3, 3], axis=1)
            r = evaluate(cam.times, cam.poses, cam.times, T, "sim3", deltas=(1,), max_diff=1e-6)
            row = {"scene": scene, "trajectory": traj, "seed": seed, **step_response(pred, true)}
            row.update(ate=r["ate_rmse"], rpe_t=r["rpe_t"], scale=r["scale"])
            rows.append(row)
            print(
                f"{scene}:{traj} {seed}: corr {_f(row['step_corr'], '+.2f')} "
                f"slope {_f(row['step_slope'], '.2f')} | step still "
                f"{row['pred_still_m'] if row['pred_still_m'] is None else round(row['pred_still_m'], 3)} "
                f"moving {row['pred_moving_m']:.3f} (true {row['true_moving_m']:.3f}) | "
                f"ATE {row['ate']:.3f} RPE_t {row['rpe_t']:.4f} scale {row['scale']:.2f}",
                flush=True,
            )
    mean = {
        k: float(np.mean([r[k] for r in rows if r[k] is not None]))
        for k in ("step_corr", "step_slope", "ate", "rpe_t")
        if any(r[k] is not None for r in rows)
    }
    print("mean " + " ".join(f"{k} {v:.4f}" for k, v in mean.items()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"package": a.package, "frames": a.frames, "rows": rows, "mean": mean}, f, indent=1)


if __name__ == "__main__":
    main()
