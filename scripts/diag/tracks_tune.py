"""How much should the track refinement trust the model's depth? Mean ATE /
RPE_t / RPE_r over five validation sequences (seeds 500 + 100 k, one per
held-out kind: outside the default's training seeds, 500,000-999,999, and
the held-out range, 1,000,000+) for each
``depth_rel`` / ``prior_trans_rel`` and mode, against the bare model. The
shipped ``TrackConfig`` defaults and ``run``'s default mode were chosen from
this table, not from the held-out one. models/MODEL_CARD.md, "Session 7", has the figures.

    .venv/bin/python scripts/diag/tracks_tune.py models/default [FRAMES]
"""

import sys

import numpy as np
from abot_devices.heldout import HELDOUT
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import evaluate
from abot_edge.tracks import TrackConfig

# the first version's translation prior (0.3 across) at four depth weights, then
# the depth weight kept and the prior tightened
SETTINGS = (
    [None]
    + [
        TrackConfig(mode=m, depth_rel=r, prior_trans_rel=0.3)
        for r in (1.0, 2.0, 4.0, 8.0)
        for m in ("rotation", "direction")
    ]
    + [
        TrackConfig(mode=m, depth_rel=8.0, prior_trans_rel=p)
        for p in (0.1, 0.05, 0.02)
        for m in ("rotation", "direction")
    ]
)


def main(model: str, n: int) -> None:
    cams = [SimCamera(scene, traj, n_frames=n, seed=500 + 100 * k) for k, (scene, traj) in enumerate(HELDOUT)]
    frames = [[f for f in cam] for cam in cams]
    for cfg in SETTINGS:
        scores = []
        for cam, fr in zip(cams, frames, strict=True):
            with StreamingReconstructor(model, pose_only=True, track_refine=cfg) as rec:
                T = np.stack([rec.step(f.image, timestamp=f.t_ns * 1e-9).T_world_cam for f in fr])
            r = evaluate(cam.times, cam.poses, cam.times, T, "sim3", deltas=(1,), max_diff=1e-6)
            scores.append((r["ate_rmse"], r["rpe_t"], r["rpe_r"]))
        a, t, rr = np.mean(scores, 0)
        name = (
            "model"
            if cfg is None
            else f"{cfg.mode} depth_rel {cfg.depth_rel:g} prior_trans_rel {cfg.prior_trans_rel:g}"
        )
        print(f"{name}: {a:.3f} / {t:.4f} / {rr:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 150)
