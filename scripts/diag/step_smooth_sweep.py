"""How the step-length filter's time constant plays on a package
(``abot_edge.stepfilter``; models/MODEL_CARD.md, "Session 11"). One pass per
sequence through the SDK with the filter off records each frame's step and
the parallax check's factor; every time constant is then replayed on those
steps with the SDK's own ``StepLengthFilter`` (the result equals a run with
``--step-smooth TAU``: the filter changes no input of the model or the
tracks), and the trajectory rebuilt and scored (Sim(3) RPE_t, gap 1).

Sets (``--sets``): ``table`` the published held-out table (10 sequences),
``val`` its validation twin (seed base 500), ``varied`` / ``varied_val``
the varied-speed drives (held out / validation), ``recorded`` the held-out
KITTI 00 / EuRoC V1_02 stretches, ``recval`` validation stretches of the same
recordings (KITTI 00 @400-700, EuRoC @80/@120, seeds 510-515).

    .venv/bin/python scripts/diag/step_smooth_sweep.py PACKAGE [--sets val,varied_val,recval]
        [--taus 0.19,0.3,0.63,1,1.3,2.2] [--track-refine direction] [--json OUT]
"""

import argparse
import json

import numpy as np
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import evaluate
from abot_edge.se3 import compose_steps, relative_steps
from abot_edge.stepfilter import StepLengthFilter

_REC = ("kitti00@0", "kitti00@100", "kitti00@200", "kitti00@300", "euroc_v102@0", "euroc_v102@40")
_RECVAL = ("kitti00@400", "kitti00@500", "kitti00@600", "kitti00@700", "euroc_v102@80", "euroc_v102@120")
_KINDS = (("street", "drive"), ("room", "handheld"), ("field", "quadruped"), ("street", "quadruped"))
_TABLE = (*_KINDS, ("room", "real:fr2_desk"))


def _kinds(kinds, base: int, seeds: int) -> list[tuple[str, str, int]]:
    """The seeds ``heldout`` gives them: sequence k, seed s -> base + 100 k + s."""
    return [(sc, tr, base + 100 * k + s) for k, (sc, tr) in enumerate(kinds) for s in range(seeds)]


def _recorded(names) -> list[tuple[str, str]]:
    return [("street" if r.startswith("kitti") else "room", f"real:{r}") for r in names]


SETS = {
    "table": _kinds(_TABLE, 1_000_000, 2),
    "val": _kinds(_TABLE, 500, 2),
    "varied": _kinds((("street", "drive-varied"),), 1_000_000, 3),
    "varied_val": _kinds((("street", "drive-varied"),), 500, 3),
    "recorded": _kinds(_recorded(_REC), 1_000_000, 1),
    "recval": [(sc, tr, 510 + k) for k, (sc, tr) in enumerate(_recorded(_RECVAL))],
}


def record(package: str, scene: str, traj: str, seed: int, frames: int, track_refine: str | None) -> dict:
    cam = SimCamera(scene, traj, n_frames=frames, seed=seed)
    T, raw, shrink, ts = [], [], [], []
    with StreamingReconstructor(package, pose_only=True, track_refine=track_refine) as rec:
        for f in cam:
            r = rec.step(f.image, timestamp=f.t_ns * 1e-9)
            T.append(r.T_world_cam)
            ts.append(f.t_ns * 1e-9)
            if r.T_prev_cur is not None:
                s = float(r.tracks.get("length_scale", 1.0)) if r.tracks else 1.0
                raw.append(float(np.linalg.norm(r.T_prev_cur[:3, 3])) / s)  # what the filter would see
                shrink.append(s)
    return {"T": np.stack(T), "raw": np.array(raw), "shrink": np.array(shrink), "t": np.array(ts), "cam": cam}


def score(seq: dict, tau: float | None) -> float:
    T, t = seq["T"], seq["t"]
    S = relative_steps(T)
    if tau:
        f = StepLengthFilter(tau)
        dts = np.diff(t)
        want = np.array([f.update(L, dt) for L, dt in zip(seq["raw"], dts, strict=True)]) * seq["shrink"]
        have = np.linalg.norm(S[:, :3, 3], axis=1)
        S = S.copy()
        S[:, :3, 3] *= (want / np.maximum(have, 1e-300))[:, None]
        T = compose_steps(T[0], S)
    gt = seq["cam"].poses
    return evaluate(t, gt, t, T, "sim3", deltas=(1,), max_diff=1e-6)["rpe_t"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("package")
    ap.add_argument("--sets", default="val,varied_val,recval")
    ap.add_argument("--taus", default="0.19,0.3,0.63,1,1.3,2.2")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--track-refine", default="direction", help="the SDK's track mode (off: the model alone)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    taus = [None] + [float(x) for x in a.taus.split(",")]
    mode = None if a.track_refine == "off" else a.track_refine
    out = {"package": a.package, "track_refine": mode, "taus": taus, "sets": {}}
    head = " ".join(f"{'off' if x is None else f'{x:g}s':>7s}" for x in taus)
    for name in a.sets.split(","):
        rows = []
        for scene, traj, seed in SETS[name]:
            seq = record(a.package, scene, traj, seed, a.frames, mode)
            rpe = [score(seq, tau) for tau in taus]
            rows.append({"scene": scene, "trajectory": traj, "seed": seed, "rpe_t": rpe})
            print(f"{name:10s} {scene}:{traj:18s} {seed:8d} | " + " ".join(f"{x:7.4f}" for x in rpe), flush=True)
        mean = np.mean([r["rpe_t"] for r in rows], axis=0).tolist()
        out["sets"][name] = {"rows": rows, "mean_rpe_t": mean}
        print(f"{'MEAN ' + name:40s} | {head}\n{'':40s} | " + " ".join(f"{x:7.4f}" for x in mean), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
