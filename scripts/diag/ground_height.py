"""Does a package's geometry know its step? Per frame of four held-out ground
sequences: the predicted / true step length against the camera height above
the ground plane fitted (RANSAC) to the model's own points / the true height.
If the two ratios moved together, a known camera height could fix the step
length in the SDK (the monocular-driving trick); models/MODEL_CARD.md,
"Session 6", has the figures for the default.

    .venv/bin/python scripts/diag/ground_height.py models/default [FRAMES]
"""

import sys

import numpy as np
from abot_devices.sim import SimCamera
from abot_edge import StreamingReconstructor
from abot_edge.se3 import relative_steps

SEQUENCES = (
    ("street", "drive", 1000000),
    ("street", "drive", 1000001),
    ("street", "quadruped", 1000300),
    ("field", "quadruped", 1000200),
)


def ground_height(P: np.ndarray, rng, iters: int = 60, tol: float = 0.03) -> float:
    """Distance of the camera to the dominant level plane in the lower half of
    a point map ``[H, W, 3]`` (OpenCV axes), or NaN."""
    H = P.shape[0]
    Q = P[H // 2 :].reshape(-1, 3)
    Q = Q[np.isfinite(Q).all(1) & (Q[:, 1] > 0)]  # below the optical axis (y down)
    if len(Q) < 50:
        return float("nan")
    Q = Q[rng.choice(len(Q), min(len(Q), 3000), replace=False)]
    best, n_best = None, 0
    for _ in range(iters):
        a, b, c = Q[rng.choice(len(Q), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        if abs(n[1]) < 0.8:  # roughly level for a level camera
            continue
        d = -n @ a
        inl = np.abs(Q @ n + d) < tol * abs(d)
        if inl.sum() > n_best:
            n_best, best = inl.sum(), inl
    if best is None:
        return float("nan")
    X = Q[best]
    c = X.mean(0)
    n = np.linalg.svd(X - c)[2][2]
    return float(abs(n @ c))


def cv(x: np.ndarray) -> float:
    return float(np.std(x) / np.mean(x))


def main(model: str, n: int) -> None:
    for scene, traj, seed in SEQUENCES:
        cam = SimCamera(scene, traj, n_frames=n, seed=seed)
        rng = np.random.default_rng(0)
        T, hs = [], []
        with StreamingReconstructor(model) as rec:
            for f in cam:
                r = rec.step(f.image, timestamp=f.t_ns * 1e-9)
                T.append(r.T_world_cam)
                hs.append(ground_height(r.points_cam, rng))
        true = np.linalg.norm(relative_steps(cam.poses)[:, :3, 3], axis=1)
        pred = np.linalg.norm(relative_steps(np.stack(T))[:, :3, 3], axis=1)
        hr = np.array(hs[1:]) / cam.poses[1:, 2, 3]  # world z up, ground at 0 in street and field
        sr = pred / true
        ok = np.isfinite(hr)
        print(
            f"{scene} {traj} {seed}: plane found {ok.mean():.2f}, step ratio {sr.mean():.2f} (cv {cv(sr):.2f}), "
            f"height ratio {hr[ok].mean():.2f} (cv {cv(hr[ok]):.2f}), corr {np.corrcoef(sr[ok], hr[ok])[0, 1]:.2f}, "
            f"step / height cv {cv(sr[ok] / hr[ok]):.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 90)
