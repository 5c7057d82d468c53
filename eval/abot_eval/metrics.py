"""Trajectory metrics (numpy only): timestamp association, Umeyama alignment,
ATE and RPE the way evo computes them (cross-checked in tests/sdk/test_metrics.py).
"""

from __future__ import annotations

import numpy as np
from abot_edge.errors import InputError
from abot_edge.se3 import compose_steps, inv_T, so3_log

ALIGNS = ("sim3", "se3", "none")


def associate(t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01, offset: float = 0.0):
    """Indices (i_ref, i_est) of matching timestamps, evo's rule: for every
    stamp of the shorter trajectory, the nearest stamp of the other one within
    ``max_diff`` s (``offset`` is added to the estimate's stamps)."""
    t_ref, t_est = np.asarray(t_ref, float), np.asarray(t_est, float) + offset
    swap = len(t_est) > len(t_ref)
    short, long_ = (t_ref, t_est) if swap else (t_est, t_ref)
    order = np.argsort(long_, kind="stable")
    sl = long_[order]
    pos = np.clip(np.searchsorted(sl, short), 1, max(1, len(sl) - 1))
    left, right = sl[pos - 1], sl[np.minimum(pos, len(sl) - 1)]
    nearest = np.where(np.abs(short - left) <= np.abs(short - right), pos - 1, np.minimum(pos, len(sl) - 1))
    ok = np.abs(sl[nearest] - short) <= max_diff
    i_short, i_long = np.flatnonzero(ok), order[nearest[ok]]
    i_ref, i_est = (i_short, i_long) if swap else (i_long, i_short)
    if len(i_est) < 2:
        raise InputError(f"only {len(i_est)} poses associate within {max_diff=} s; check the timestamps (offset?)")
    return i_ref, i_est


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """R, t, s minimising ``|| dst - (s R src + t) ||`` (Umeyama 1991); ``[N, 3]`` each."""
    if src.shape != dst.shape or src.shape[0] < 3:
        raise InputError(f"umeyama needs >= 3 matching points, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align(T_gt: np.ndarray, T_est: np.ndarray, mode: str = "sim3") -> tuple[np.ndarray, float]:
    """Aligned copy of ``T_est [N, 4, 4]`` onto ``T_gt`` by positions; returns (T, scale)."""
    if mode not in ALIGNS:
        raise ValueError(f"unknown align {mode=}; one of {ALIGNS}")
    if mode == "none":
        return T_est.copy(), 1.0
    R, t, s = umeyama(T_est[:, :3, 3], T_gt[:, :3, 3], with_scale=mode == "sim3")
    out = T_est.copy()
    out[:, :3, :3] = R @ T_est[:, :3, :3]
    out[:, :3, 3] = s * T_est[:, :3, 3] @ R.T + t
    return out, s


def constant_velocity(T_gt: np.ndarray) -> np.ndarray:
    """Baseline trajectory: the first ground-truth step ``T_0^-1 T_1`` repeated."""
    step = inv_T(T_gt[0]) @ T_gt[1]
    return compose_steps(T_gt[0], np.repeat(step[None], len(T_gt) - 1, axis=0))


def _stats(e: np.ndarray) -> dict:
    return {
        "rmse": float(np.sqrt((e**2).mean())),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "max": float(e.max()),
        "std": float(e.std()),
    }


def ate(T_gt: np.ndarray, T_est: np.ndarray, mode: str = "sim3") -> dict:
    """Absolute trajectory error (translation part, metres of the reference)."""
    T_al, s = align(T_gt, T_est, mode)
    e = np.linalg.norm(T_al[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    return {**_stats(e), "scale": s, "errors": e}


def rpe(T_gt: np.ndarray, T_est: np.ndarray, delta: int = 1) -> dict:
    """Relative pose error over frame gaps ``delta``: E = (G_i^-1 G_j)^-1 (P_i^-1 P_j);
    translation in reference units, rotation in degrees."""
    if delta < 1 or delta >= len(T_gt):
        raise InputError(f"{delta=} must be in [1, {len(T_gt) - 1}]")
    Gi, Gj, Pi, Pj = T_gt[:-delta], T_gt[delta:], T_est[:-delta], T_est[delta:]
    E = inv_T(inv_T(Gi) @ Gj) @ (inv_T(Pi) @ Pj)
    et = np.linalg.norm(E[:, :3, 3], axis=1)
    er = np.degrees([np.linalg.norm(so3_log(R)) for R in E[:, :3, :3]])
    return {"trans": _stats(et), "rot_deg": _stats(np.asarray(er)), "trans_errors": et, "rot_errors": np.asarray(er)}


def evaluate(
    t_gt,
    T_gt,
    t_est,
    T_est,
    mode: str = "sim3",
    deltas=(1, 5, 10),
    max_diff: float = 0.01,
    associate_stamps: bool = True,
) -> dict:
    """The JSON of ``abot-edge eval``: ATE after alignment, RPE (after the same
    alignment) at several gaps, per-frame running errors for plots."""
    if associate_stamps:
        i_g, i_e = associate(t_gt, t_est, max_diff)
    else:
        n = min(len(T_gt), len(T_est))
        i_g = i_e = np.arange(n)
    G, P = np.asarray(T_gt)[i_g], np.asarray(T_est)[i_e]
    a = ate(G, P, mode)
    P_al, _ = align(G, P, mode)
    out = {
        "n_poses": len(G),
        "align": mode,
        "ate_rmse": a["rmse"],
        "ate": {k: a[k] for k in _stats(a["errors"])},
        "scale": a["scale"],
    }
    rp = {}
    for d in deltas:
        if d < len(G):
            r = rpe(G, P_al, d)
            rp[str(d)] = {"trans": r["trans"], "rot_deg": r["rot_deg"]}
    first = rp.get("1") or next(iter(rp.values()))
    out.update(rpe_t=first["trans"]["rmse"], rpe_r=first["rot_deg"]["rmse"], rpe=rp)
    series = {"ate": a["errors"], "aligned": P_al, "gt": G}
    if len(G) > 1:  # running RPE at gap 1, per frame pair
        r1 = rpe(G, P_al, 1)
        series.update(rpe_t=r1["trans_errors"], rpe_r=r1["rot_errors"])
    out["_series"] = series
    return out
