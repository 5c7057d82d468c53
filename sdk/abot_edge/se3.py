"""SE(3)/SO(3) in float64 numpy: the pose chain and its conventions.

``T_a_b`` maps points of frame b into frame a; poses are camera-to-world
(``T_world_cam``); quaternions are TUM order ``qx qy qz qw``.
"""

from __future__ import annotations

import numpy as np


def svd_orthogonalize(m9: np.ndarray) -> np.ndarray:
    """Nearest rotation to a raw row-major 3x3 (``[..., 9] -> [..., 3, 3]``)."""
    M = np.asarray(m9, dtype=np.float64).reshape(*np.shape(m9)[:-1], 3, 3)
    U, _, Vh = np.linalg.svd(M)
    d = np.linalg.det(U @ Vh)
    D = np.ones(U.shape[:-1])
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vh


def reorthonormalize(R: np.ndarray) -> np.ndarray:
    """Project a drifting rotation back onto SO(3)."""
    return svd_orthogonalize(np.asarray(R).reshape(*np.shape(R)[:-2], 9))


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: ``[..., 3]`` -> ``[..., 3, 3]`` (``skew(v) @ x == v x x``)."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Axis-angle ``[3]`` (rad) -> rotation ``[3, 3]`` (Rodrigues); a batch
    ``[..., 3]`` -> ``[..., 3, 3]``, row by row the same."""
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 1:
        w = w.reshape(3)
    th2 = np.sum(w * w, -1)[..., None, None]
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1 - th2 / 6, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24, (1 - np.cos(th)) / np.where(small, 1.0, th2))
    Wx = skew(w)
    return np.eye(3) + a * Wx + b * (Wx @ Wx)


def so3_log(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if np.pi - th < 1e-4:  # near pi: axis from the symmetric part
        A = (R + np.eye(3)) / 2
        axis = A[np.argmax(np.diag(A))]
        axis = axis / np.linalg.norm(axis)
        return axis * th
    return v * th / (2 * np.sin(th))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1
    return out


def relative_steps(T: np.ndarray) -> np.ndarray:
    """Consecutive relative poses ``T_{k-1}^-1 T_k`` of a trajectory ``[N, 4, 4]`` -> ``[N-1, 4, 4]``."""
    return inv_T(T[:-1]) @ np.asarray(T[1:], dtype=np.float64)


def compose_steps(T_first: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Inverse of ``relative_steps``: the trajectory ``[N+1, 4, 4]`` that starts at
    ``T_first`` and moves by ``steps [N, 4, 4]`` (each in the previous pose's frame)."""
    out = [np.asarray(T_first, dtype=np.float64)]
    for step in np.asarray(steps, dtype=np.float64):
        out.append(out[-1] @ step)
    return np.stack(out)


def interpolate_poses(ts: np.ndarray, T: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Poses ``[N, 4, 4]`` stamped ``ts`` (increasing) sampled at the times
    ``want``: positions linearly, rotations along the geodesic between the two
    neighbouring poses; clamped to the first / last pose outside ``ts``."""
    ts, T, want = np.asarray(ts, np.float64), np.asarray(T, np.float64), np.asarray(want, np.float64)
    out = np.tile(np.eye(4), (len(want), 1, 1))
    if len(ts) == 1:
        out[:] = T[0]
        return out
    i = np.clip(np.searchsorted(ts, want, side="right") - 1, 0, len(ts) - 2)
    a = np.clip((want - ts[i]) / np.maximum(ts[i + 1] - ts[i], 1e-12), 0.0, 1.0)
    for k, (j, f) in enumerate(zip(i, a, strict=True)):
        R0, R1 = T[j, :3, :3], T[j + 1, :3, :3]
        out[k, :3, :3] = R0 @ so3_exp(f * so3_log(R0.T @ R1))
        out[k, :3, 3] = (1 - f) * T[j, :3, 3] + f * T[j + 1, :3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T [4, 4]``, points ``[..., 3]`` -> ``[..., 3]`` (float32 out for maps)."""
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    return points @ R.T + t


def rot_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation -> unit quaternion ``[qx, qy, qz, qw]`` with qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quat_xyzw_to_rot(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class PoseChain:
    """``T_world_cur = T_world_prev @ T_prev_cur`` in float64.

    The rotation is re-orthonormalised every ``reortho_every`` steps so that
    rounding never lets the chain leave SO(3) on streams of any length.
    """

    def __init__(self, T_world_first: np.ndarray | None = None, reortho_every: int = 1):
        self._T0 = np.eye(4) if T_world_first is None else np.asarray(T_world_first, dtype=np.float64).copy()
        self.reortho_every = max(1, int(reortho_every))
        self.reset()

    def reset(self) -> None:
        self.T_world_cur = self._T0.copy()
        self.n = 0

    def push(self, T_prev_cur: np.ndarray) -> np.ndarray:
        T = self.T_world_cur @ np.asarray(T_prev_cur, dtype=np.float64)
        self.n += 1
        if self.n % self.reortho_every == 0:
            T[:3, :3] = reorthonormalize(T[:3, :3])
        T[3] = (0, 0, 0, 1)
        self.T_world_cur = T
        return T.copy()
