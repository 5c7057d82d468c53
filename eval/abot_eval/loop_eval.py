"""Loop closure on the simulated camera: the stream with and without the
loop-closure backend, against ground truth.

``odometry="model"`` uses the model's own chain. ``odometry="noisy"`` keeps
everything else of the model (descriptors, the verification windows, point
maps) but replaces its relative poses by ground truth with injected drift
(a yaw bias, a scale drift and white noise), brought into the model's units
by the ratio of true to predicted depth on the first frame: the backend is
then tested on a known, controllable drift.
"""

from __future__ import annotations

import time

import numpy as np
from abot_edge import StreamingReconstructor
from abot_edge.loop import LoopClosure, LoopConfig
from abot_edge.se3 import PoseChain, inv_T, make_T, relative_steps, so3_exp, so3_log
from abot_eval.metrics import evaluate
from abot_sim import SimCamera

NOISE = {"yaw_deg": 0.25, "scale": 0.002, "rot_sigma_deg": 0.05, "trans_sigma": 0.02}


def noisy_steps(T_gt: np.ndarray, unit: float, noise: dict, seed: int) -> list[np.ndarray]:
    """Relative poses T_prev_cur of ``T_gt`` divided by ``unit`` (metres per
    model unit) with drift: ``yaw_deg`` per frame about the camera's vertical
    axis, translation scaled by (1 + ``scale``)^k, white rotation noise
    (``rot_sigma_deg``) and translation noise (``trans_sigma`` of the step)."""
    rng = np.random.default_rng(seed)
    out = []
    for k, rel in enumerate(relative_steps(T_gt), start=1):
        w = np.radians(noise["rot_sigma_deg"]) * rng.standard_normal(3)
        w[1] += np.radians(noise["yaw_deg"])
        t = rel[:3, 3] / unit * (1 + noise["scale"]) ** k
        t = t + noise["trans_sigma"] * np.linalg.norm(t) * rng.standard_normal(3)
        out.append(make_T(rel[:3, :3] @ so3_exp(w), t))
    return out


def run_loop_sequence(
    model_dir,
    scene: str = "loop",
    trajectory: str | None = None,
    n_frames: int = 400,
    seed: int = 1_000_123,
    odometry: str = "model",
    noise: dict | None = None,
    cfg: LoopConfig | None = None,
    loop: bool = True,
    threads: int | None = None,
    inject_wrong: bool = False,
    wait: bool = True,
) -> dict:
    """Stream one simulated sequence; -> metrics of the raw chain and (with
    ``loop``) of the loop-closed trajectory, the backend's statistics, each
    accepted loop's true distance and pose error, and per-frame latency of
    the stream side (``rec.step`` + ``lc.push``).

    ``wait``: each keyframe's query is done before the next frame is read
    (outside the latency timing), so the loops found do not depend on how
    busy the machine is; ``wait=False`` runs the backend as ``run`` does,
    behind the stream, dropping queries when it falls behind (the latency
    figures under load)."""
    if odometry not in ("model", "noisy"):
        raise ValueError(f"{odometry=}: model or noisy")
    rec = StreamingReconstructor(model_dir, threads=threads, descriptors=loop, keep_image=loop)
    cam = SimCamera(scene, trajectory, n_frames=n_frames, width=rec.W, height=rec.H, seed=seed)
    lc = LoopClosure(model_dir, cfg or LoopConfig()) if loop else None
    T_gt = np.stack([cam.gt(i)["T_world_cam"] for i in range(n_frames)])
    steps = chain = None
    unit = None  # metres per model unit (noisy odometry); else the Sim(3) fit's scale
    t, est, lat = [], [], []
    try:
        for i, fr in enumerate(cam):
            t0 = time.perf_counter()
            r = rec.step(fr.image, fr.t_ns * 1e-9, dense=True if (odometry == "noisy" and i == 0) else None)
            if odometry == "noisy":
                if i == 0:  # metres per model unit, from the first frame's depth
                    depth = cam.frame_with_gt(0)["depth"]
                    ok = (depth > 0) & (r.points_cam[..., 2] > 1e-6)
                    unit = float(np.median(depth[ok] / r.points_cam[..., 2][ok]))
                    steps, chain = noisy_steps(T_gt, unit, noise or NOISE, seed), PoseChain()
                else:
                    r.T_prev_cur = steps[i - 1]
                    r.T_world_cam = chain.push(r.T_prev_cur)
            if lc is not None:
                lc.push(r)
            lat.append(time.perf_counter() - t0)
            if lc is not None and wait:
                lc.drain()
            t.append(r.timestamp)
            est.append(r.T_world_cam)
        wrong = None
        if lc is not None:
            lc.drain()  # every queued verification done before the figures are read
            if inject_wrong:
                wrong = inject_wrong_candidate(lc, T_gt)
    finally:
        if lc is not None:
            lc.close(drain=False)
        rec.close()
    t, est = np.asarray(t), np.stack(est)
    keep = ("ate_rmse", "rpe_t", "rpe_r", "scale")

    def metrics(E):
        m = evaluate(t, T_gt, t, E, "sim3", deltas=(1,), max_diff=1e-3)
        return {k: m[k] for k in keep}

    lat_ms = 1000 * np.asarray(lat[10:])
    out = {
        "scene": scene,
        "trajectory": cam.trajectory,
        "frames": n_frames,
        "seed": seed,
        "odometry": odometry,
        "raw": metrics(est),
        "latency_ms": {
            "mean": float(lat_ms.mean()),
            "median": float(np.median(lat_ms)),
            "p95": float(np.percentile(lat_ms, 95)),
        },
        "revisits": revisit_frames(T_gt, (cfg or LoopConfig()).exclude_frames),
    }
    if lc is not None:
        _, T_lc = lc.trajectory()
        out["lc"] = metrics(T_lc)
        out["backend"] = lc.summary()
        m_per_unit = unit if unit is not None else out["raw"]["scale"]
        out["loops"] = [loop_error(e, T_gt, m_per_unit) for e in lc.loops]
        out["wrong_candidate"] = wrong
        out["_lc"] = lc
    return out


def loop_error(e, T_gt: np.ndarray, m_per_unit: float) -> dict:
    """An accepted loop against the truth: the frames' true distance, the
    error of the loop's rotation and of its translation (model units times
    ``m_per_unit``) against the true relative pose."""
    true = inv_T(T_gt[e.frame_j]) @ T_gt[e.frame_i]
    return {
        "frame_i": e.frame_i,
        "frame_j": e.frame_j,
        "true_distance_m": float(np.linalg.norm(true[:3, 3])),
        "rot_err_deg": float(np.degrees(np.linalg.norm(so3_log(e.T_j_i[:3, :3].T @ true[:3, :3])))),
        "trans_err_m": float(np.linalg.norm(m_per_unit * e.T_j_i[:3, 3] - true[:3, 3])),
        "ncc": e.checks["ncc"],
        "inliers": min(e.checks["inliers_fwd"], e.checks["inliers_bwd"]),
    }


def revisit_frames(T_gt: np.ndarray, exclude: int, radius: float = 2.0) -> int:
    """How many frames come within ``radius`` metres of a place passed more
    than ``exclude`` frames earlier (0: the sequence never revisits)."""
    p = T_gt[:, :3, 3]
    n = 0
    for i in range(exclude + 1, len(p)):
        n += bool((np.linalg.norm(p[: i - exclude] - p[i], axis=1) < radius).any())
    return n


def inject_wrong_candidate(lc: LoopClosure, T_gt: np.ndarray, min_distance: float = 15.0) -> dict | None:
    """Propose the keyframe pair (last keyframe, a keyframe far from it in
    truth) to the verifier; -> what happened."""
    frames = np.asarray(lc._kf_frames)
    i = len(frames) - 1
    d = np.linalg.norm(T_gt[frames, :3, 3] - T_gt[frames[i], :3, 3], axis=1)
    far = np.flatnonzero((d > min_distance) & (np.arange(len(frames)) < i - lc.cfg.seq_len))
    if not len(far):
        return None
    j = int(far[np.argmax(d[far])])
    n_rej = len(lc.rejected)
    edge = lc.try_loop(i, j)
    return {
        "frame_i": int(frames[i]),
        "frame_j": int(frames[j]),
        "true_distance_m": float(d[j]),
        "accepted": edge is not None,
        "checks": lc.rejected[-1]["checks"] if len(lc.rejected) > n_rej else (edge.checks if edge else None),
    }


def measure_checks(
    model_dir,
    source: str,
    exclude: int = 90,
    radius: float = 2.0,
    angle_deg: float = 30.0,
    false_share: float = 0.1,
    max_pairs: int = 80,
    seed: int = 0,
    threads: int | None = None,
) -> dict:
    """What the verifier's checks measure on true and false revisits of a
    source with ground truth (``sim:...`` or a dataset layout): the figures
    ``LoopConfig``'s thresholds are set from, to be re-measured for another
    model. The stream runs as ``run`` runs it (tracks and the step filter);
    each keyframe more than ``exclude`` frames after a place it comes back to
    (within ``radius`` metres and ``angle_deg``) is paired with the nearest
    such keyframe (a true revisit), and ``false_share`` of the keyframes with
    a random keyframe at least 3 ``radius`` or 60 degrees away (a false one).
    -> ``{"true": {check: percentiles}, "false": {...}, "pairs": [...]}``."""
    from abot_devices import open_source
    from abot_edge.loop import LoopVerifier, fundamental_inliers, median_depth
    from abot_edge.se3 import inv_T, so3_log

    cfg = LoopConfig()
    rec = StreamingReconstructor(
        model_dir, threads=threads, keep_image=True, track_refine="direction", step_smooth_s="auto"
    )
    imgs, depth, T_gt, steps = [], [], [], []
    with open_source(source) as src:
        for fr in src:
            gt = src.gt(fr.index)
            r = rec.step(fr.image, fr.t_ns * 1e-9, dense=True)
            imgs.append(np.clip(r.image * 255.0 + 0.5, 0, 255).astype(np.uint8))
            depth.append(median_depth(r.points_cam, r.conf))
            T_gt.append(np.full((4, 4), np.nan) if gt is None else gt["T_world_cam"])
            if r.T_prev_cur is not None:
                steps.append(float(np.linalg.norm(r.T_prev_cur[:3, 3])))
    rec.close()
    T_gt = np.stack(T_gt)
    kf = np.arange(cfg.context, len(imgs), cfg.kf_every)
    kf = kf[np.isfinite(T_gt[kf]).all((1, 2))]

    def rel(a, b):
        T = inv_T(T_gt[b]) @ T_gt[a]
        return float(np.linalg.norm(T[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(T[:3, :3])))), T

    rng = np.random.default_rng(seed)
    pairs = []
    for f in kf:
        earlier = kf[kf < f - exclude]
        if not len(earlier):
            continue
        r = [rel(f, g)[:2] for g in earlier]
        true = [g for g, (d, a) in zip(earlier, r, strict=True) if d < radius and a < angle_deg]
        if true:
            pairs.append((int(f), int(min(true, key=lambda g: rel(f, g)[0])), True))
        far = [g for g, (d, a) in zip(earlier, r, strict=True) if d > 3 * radius or a > 60]
        if far and rng.random() < false_share:
            pairs.append((int(f), int(rng.choice(far)), False))
    if len(pairs) > max_pairs:
        pairs = [pairs[k] for k in np.linspace(0, len(pairs) - 1, max_pairs).astype(int)]
    verifier = LoopVerifier(model_dir, cfg, threads=threads or 1)
    step = float(np.median(steps)) if steps else 1.0
    rows = []
    try:
        for f, g, is_true in pairs:
            ctx = slice(f - cfg.context, f + 1), slice(g - cfg.context, g + 1)
            matches, f_inl = fundamental_inliers(imgs[f], imgs[g])
            ok, T, _, checks = verifier.verify(np.stack(imgs[ctx[0]]), np.stack(imgs[ctx[1]]), step, depth[f], depth[g])
            d, a, T_true = rel(f, g)
            rows.append(
                {
                    "frame_i": f,
                    "frame_j": g,
                    "true_revisit": is_true,
                    "distance_m": d,
                    "angle_deg": a,
                    "accepted": ok,
                    "rot_err_deg": float(np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_true[:3, :3])))),
                    "f_matches": matches,
                    "f_inliers": f_inl,
                    **checks,
                }
            )
    finally:
        verifier.close()
    keys = (
        "f_inliers",
        "inliers_fwd",
        "inliers_bwd",
        "rot_disagree_deg",
        "trans_disagree_depth",
        "model_pnp_rot_deg",
        "ncc",
        "overlap",
        "rot_err_deg",
    )

    def summary(rs):
        out = {"pairs": len(rs), "accepted": sum(r["accepted"] for r in rs)}
        for k in keys:
            v = np.array([r[k] for r in rs if r.get(k) is not None], float)
            if len(v):
                out[k] = {
                    q: float(np.percentile(v, p))
                    for q, p in (("min", 0), ("p10", 10), ("p50", 50), ("p90", 90), ("max", 100))
                }
        return out

    # what a true pair looks like once PnP has verified it (enough inliers both ways)
    verified = [r for r in rows if r["true_revisit"] and min(r["inliers_fwd"], r["inliers_bwd"]) >= cfg.min_inliers]
    return {
        "source": source,
        "exclude_frames": exclude,
        "radius_m": radius,
        "angle_deg": angle_deg,
        "config": {
            k: getattr(cfg, k)
            for k in (
                "min_inliers",
                "max_rot_deg",
                "max_trans_depth",
                "max_model_pnp_deg",
                "min_ncc",
                "min_overlap",
                "min_f_inliers",
            )
        },
        "true": summary([r for r in rows if r["true_revisit"]]),
        "true_with_pnp_inliers": summary(verified),
        "false": summary([r for r in rows if not r["true_revisit"]]),
        "pairs": rows,
    }
