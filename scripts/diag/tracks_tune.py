"""Tune the track refinement on validation sequences, never on the held-out
ones. Two sets, both outside the default's training seeds (500,000-999,999)
and the held-out range (1,000,000+):

- ``sim``: the five held-out kinds at seeds 500 + 100 k + s, s < 3 (the
  simulator's own trajectories, all at constant speed);
- ``real``: recorded motion (KITTI 00 stretches in the street, EuRoC V1_02 and
  TUM fr1_xyz in the room) at stretches and seeds the real-motion held-out
  table does not use.

Phase 1 streams each sequence once through the package with the shipped
track refinement and caches, per frame, the model-resolution gray image,
the model's depth and confidence, its own step (``FrameResult.tracks["T_model"]``) and the
focal the refinement used (``--cache``, npz per sequence). Phase 2 re-runs
``refine_step`` offline for every setting (about 15 s per setting and set on
two cores), so a grid costs minutes instead of hours. Prints mean ATE /
RPE_t / RPE_r per setting and set, and the per-sequence RPE_t.
models/MODEL_CARD.md ("Session 7", "Session 8") has the figures.

    .venv/bin/python scripts/diag/tracks_tune.py models/default [FRAMES] [--cache DIR]
"""

import argparse
from pathlib import Path

import numpy as np
from abot_devices.heldout import HELDOUT
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import constant_velocity, evaluate
from abot_edge.se3 import compose_steps, relative_steps
from abot_edge.tracks import TrackConfig, refine_step, to_gray_u8

SETS = {
    "sim": [(scene, traj, 500 + 100 * k + s) for k, (scene, traj) in enumerate(HELDOUT) for s in range(3)],
    "real": [
        *[("street", f"real:kitti00@{t}", 500 + 100 * i) for i, t in enumerate((50, 150, 250, 350, 420))],
        ("room", "real:euroc_v102@20", 1000),
        ("room", "real:euroc_v102@60", 1100),
        ("room", "real:fr1_xyz@0", 1200),
        ("room", "real:fr1_xyz@12", 1300),
        ("field", "real:euroc_v102@30", 1400),
    ],
}
# session 7's shipped setting, session 8's (sigma 1 px, gate 3), and the other modes
SETTINGS = {
    "session 7 direction (sigma 0.5, gate 6)": TrackConfig(mode="direction", sigma_px=0.5, gate=6.0),
    "direction (shipped)": TrackConfig(mode="direction"),
    "rotation": TrackConfig(mode="rotation"),
    "full": TrackConfig(mode="full"),
    "full, depth_rel 2": TrackConfig(mode="full", depth_rel=2.0),
    "full, prior_length_rel 0.5": TrackConfig(mode="full", prior_length_rel=0.5),
}


def dump(model: str, scene: str, traj: str, seed: int, n: int, path: Path) -> None:
    cam = SimCamera(scene, traj, n_frames=n, seed=seed)
    gray, z, conf, steps, focal = [], [], [], [np.eye(4)], [np.nan]
    with StreamingReconstructor(model, keep_image=True, dense_every=1, track_refine="direction") as rec:
        for f in cam:
            r = rec.step(f.image, timestamp=f.t_ns * 1e-9)
            gray.append(to_gray_u8(r.image))
            z.append(r.points_cam[..., 2].astype(np.float16))
            conf.append(r.conf.astype(np.float16))
            if r.tracks is not None:
                steps.append(r.tracks["T_model"])
                focal.append(r.tracks["focal_px"])
    np.savez_compressed(
        path,
        times=cam.times,
        gt=cam.poses,
        model=np.stack(steps),
        gray=np.stack(gray),
        z=np.stack(z),
        conf=np.stack(conf),
        focal=focal,
    )


def score(d: dict, steps: np.ndarray) -> tuple[float, float, float]:
    T = compose_steps(np.eye(4), steps[1:])
    r = evaluate(d["times"], d["gt"], d["times"], T, "sim3", deltas=(1,), max_diff=1e-6)
    return r["ate_rmse"], r["rpe_t"], r["rpe_r"]


def refined(d: dict, cfg: TrackConfig | None) -> np.ndarray:
    if cfg is None:
        return d["model"]
    out = [np.eye(4)]
    for t in range(1, len(d["model"])):
        z = d["z"][t - 1].astype(np.float32)
        out.append(refine_step(d["gray"][t - 1], d["gray"][t], z, float(d["focal"][t]), d["model"][t], cfg)[0])
    return np.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("frames", nargs="?", type=int, default=150)
    ap.add_argument("--cache", default="/tmp/tracks_tune", help="phase 1's npz files (reused when present)")
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    for name, seqs in SETS.items():
        data = []
        for scene, traj, seed in seqs:
            path = cache / f"{scene}_{traj.replace(':', '-').replace('@', '-')}_{seed}_{args.frames}.npz"
            if not path.is_file():
                dump(args.model, scene, traj, seed, args.frames, path)
            data.append(dict(np.load(path)))
        cv = [np.concatenate([np.eye(4)[None], relative_steps(constant_velocity(d["gt"]))]) for d in data]
        rows = {"constant velocity": [score(d, s) for d, s in zip(data, cv, strict=True)]}
        rows["model"] = [score(d, refined(d, None)) for d in data]
        for label, cfg in SETTINGS.items():
            rows[label] = [score(d, refined(d, cfg)) for d in data]
        for label, res in rows.items():
            res = np.asarray(res)
            a, t, r = res.mean(0)
            per = " ".join(f"{x:.4f}" for x in res[:, 1])
            print(f"[{name}] {label}: {a:.3f} / {t:.4f} / {r:.2f} | RPE_t {per}", flush=True)


if __name__ == "__main__":
    main()
