"""What dropped frames do to a package's steps (session 12: a refiner that
corrects the step's length learned it at a constant frame rate, and does not
know the time between frames). Per sequence, the package sees every frame,
then the same stream with frames dropped (every DROP-th frame from frame 10 on,
so the step across a drop covers twice the motion); both are scored on the
frames the package saw (Sim(3) RPE_t at gap 1, and the step across each drop
against the true one: the median ratio predicted / true, 1 = the drop's
longer step is seen).

    .venv/bin/python scripts/diag/dropped_frames.py PACKAGE [PACKAGE ...] [--drop 7] [--frames 150]
        [--sequences street:drive:500,street:drive-varied:500,room:handheld:600] [--track-refine off]
        [--step-smooth 0] [--json OUT]
"""

import argparse
import json

import numpy as np
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import evaluate
from abot_edge.se3 import relative_steps


def run(package: str, images, times: np.ndarray, cam, keep: list[int], track_refine, step_smooth) -> dict:
    T = []
    with StreamingReconstructor(package, pose_only=True, track_refine=track_refine, step_smooth_s=step_smooth) as rec:
        for i in keep:
            T.append(rec.step(images[i], timestamp=float(times[i])).T_world_cam)
    T, t = np.stack(T), times[keep]
    gt = cam.poses[keep]
    rpe = evaluate(t, gt, t, T, "sim3", deltas=(1,), max_diff=1e-6)["rpe_t"]
    return {"T": T, "gt": gt, "rpe_t": rpe}


def drop_ratio(res: dict, keep: list[int]) -> float | None:
    """Median (predicted / true) step length across the drops over the same
    ratio on the steps without one: 1 when a drop's double step is seen."""
    pred = np.linalg.norm(relative_steps(res["T"])[:, :3, 3], axis=1)
    true = np.linalg.norm(relative_steps(res["gt"])[:, :3, 3], axis=1)
    ok = true > 1e-6
    gap = np.diff(keep) > 1
    if not (ok & gap).any() or not (ok & ~gap).any():
        return None
    r = pred[ok] / true[ok]
    return float(np.median(r[gap[ok]]) / np.median(r[~gap[ok]]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("packages", nargs="+")
    ap.add_argument("--drop", type=int, default=7, help="drop every N-th frame from frame 10 on")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--sequences", default="street:drive:500,street:drive-varied:500,room:handheld:600")
    ap.add_argument("--track-refine", default="off", help="the SDK's track mode (off: the model alone)")
    ap.add_argument("--step-smooth", type=float, default=0.0, help="the SDK's step-length filter (s; 0: off)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    if a.drop < 2:
        ap.error("--drop must be >= 2")
    mode = None if a.track_refine == "off" else a.track_refine
    smooth = a.step_smooth or None
    out = {"drop_every": a.drop, "track_refine": mode, "step_smooth_s": smooth, "rows": []}
    for spec in a.sequences.split(","):
        name, seed = spec.rsplit(":", 1)
        scene, traj = name.split(":", 1)
        seed = int(seed)
        cam = SimCamera(scene, traj, n_frames=a.frames, seed=seed)
        images = [f.image for f in cam]
        times = np.array(cam.times, np.float64)
        every = list(range(a.frames))
        dropped = [i for i in every if i < 10 or (i - 10) % a.drop != a.drop - 1]
        for pkg in a.packages:
            full = run(pkg, images, times, cam, every, mode, smooth)
            part = run(pkg, images, times, cam, dropped, mode, smooth)
            row = {
                "package": pkg,
                "sequence": f"{scene}:{traj}",
                "seed": seed,
                "rpe_t_all_frames": full["rpe_t"],
                "rpe_t_dropped": part["rpe_t"],
                "drop_step_ratio": drop_ratio(part, dropped),
            }
            out["rows"].append(row)
            dr = row["drop_step_ratio"]
            print(
                f"{pkg:32s} {scene}:{traj:14s} {seed:6d} | RPE_t all {full['rpe_t']:.4f} "
                f"dropped {part['rpe_t']:.4f} | drop step ratio {'n/a' if dr is None else f'{dr:.2f}'}",
                flush=True,
            )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
