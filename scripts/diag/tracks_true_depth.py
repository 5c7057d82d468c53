"""How far can the track refinement go? Per held-out street sequence, the
model's own steps refined (``full`` mode, true focal) on the model's depth,
on the simulator's true depth with the shipped depth noise (``depth_rel``
8: the depth only breaks ties), and on the true depth trusted
(``depth_rel`` 0.05), against constant velocity: the ceiling of the
estimator when the depth is right. models/MODEL_CARD.md, "Session 7", has the figures.

    .venv/bin/python scripts/diag/tracks_true_depth.py models/default [FRAMES]
"""

import sys

import numpy as np
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.metrics import constant_velocity, evaluate
from abot_edge.se3 import compose_steps
from abot_edge.tracks import TrackConfig, refine_step, to_gray_u8

SEQUENCES = (("street", "drive", 1000000), ("street", "drive", 1000001), ("street", "quadruped", 1000300))


def score(cam, T):
    r = evaluate(cam.times, cam.poses, cam.times, T, "sim3", deltas=(1,), max_diff=1e-6)
    return f"{r['ate_rmse']:.3f} / {r['rpe_t']:.4f} / {r['rpe_r']:.2f}"


def main(model: str, n: int) -> None:
    cfg, trusted = TrackConfig(mode="full"), TrackConfig(mode="full", depth_rel=0.05)
    for scene, traj, seed in SEQUENCES:
        with StreamingReconstructor(model, keep_image=True, track_refine=None) as rec:
            W, H = rec.W, rec.H
            cam = SimCamera(scene, traj, n_frames=n, seed=seed, width=W, height=H)
            res = [rec.step(f.image, timestamp=f.t_ns * 1e-9) for f in cam]
        f_true = cam.K[0, 0]
        steps_true, steps_trusted, steps_model = [], [], []
        for i in range(1, n):
            g0, g1 = to_gray_u8(res[i - 1].image), to_gray_u8(res[i].image)
            depth = cam.frame_with_gt(i - 1)["depth"].astype(np.float32)
            depth[depth <= 0] = 1e4  # sky: far away
            steps_true.append(refine_step(g0, g1, depth, f_true, res[i].T_prev_cur, cfg)[0])
            steps_trusted.append(refine_step(g0, g1, depth, f_true, res[i].T_prev_cur, trusted)[0])
            steps_model.append(refine_step(g0, g1, res[i - 1].points_cam[..., 2], f_true, res[i].T_prev_cur, cfg)[0])
        T0 = res[0].T_world_cam
        print(
            f"{scene} {traj} {seed}: model {score(cam, np.stack([r.T_world_cam for r in res]))} | "
            f"full on the model's depth {score(cam, compose_steps(T0, np.stack(steps_model)))} | "
            f"full on the true depth ({cfg.depth_rel:g}) {score(cam, compose_steps(T0, np.stack(steps_true)))} | "
            f"trusted ({trusted.depth_rel:g}) {score(cam, compose_steps(T0, np.stack(steps_trusted)))} | "
            f"constant velocity {score(cam, constant_velocity(cam.poses))}",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 150)
