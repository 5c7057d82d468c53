"""Held-out evaluation on the simulated camera: a model package against
(a) constant-velocity extrapolation of the first ground-truth step and
(b) classical monocular VO (OpenCV: KLT tracks + essential matrix + pose
recovery, with the true intrinsics). Seeds come from a range training never
uses (training: ``SimClips(seed_base=0)`` counts up from 0), so scenes,
textures and trajectories are unseen.
"""

from __future__ import annotations

import cv2
import numpy as np
from abot_edge import StreamingReconstructor
from abot_edge.package import load_package
from abot_edge.pinhole import FOCAL_MODES
from abot_edge.se3 import compose_steps, make_T, relative_steps, so3_log
from abot_edge.tracks import WINDOW_FRAMES, track_setting
from abot_eval.metrics import constant_velocity, evaluate
from abot_sim import SimCamera


def check_focal_mode(focal: str) -> str:
    """``focal`` as told if it is one of ``FOCAL_MODES``, else a clear error."""
    if focal not in FOCAL_MODES:
        raise ValueError(f"focal={focal!r}: one of {FOCAL_MODES}")
    return focal


# the reconstructor's counts of what the track correction did, reported per sequence / recording: the frames
# it fell back on, was anchored by PnP on, restarted from the essential matrix on, started from the previous
# step's rotation / direction on, took the tracks' direction on, lifted on the window's depth
TRACK_COUNTS = (
    "track_fallbacks",
    "track_anchored",
    "track_rescued",
    "track_rotation_from_previous",
    "track_direction_from_previous",
    "track_direction_from_tracks",
    "track_window_depth",
)

HELDOUT_SEED_BASE = 1_000_000
TRAIN_SEEDS = (500_000, 1_000_000)  # the default's clips (models/MODEL_CARD.md)
HELDOUT = (
    ("street", "drive"),
    ("room", "handheld"),
    ("field", "quadruped"),
    ("street", "quadruped"),
    ("room", "real:fr2_desk"),
)


def classical_vo(images: list[np.ndarray], K: np.ndarray) -> np.ndarray:
    """Camera-to-world poses from KLT + 5-point RANSAC; unit-length steps
    (monocular: no scale; the Sim(3) alignment fixes one global scale).
    A failed step (too few tracks) repeats the previous motion."""
    T = [np.eye(4)]
    prev = cv2.cvtColor(images[0], cv2.COLOR_RGB2GRAY)
    last = np.eye(4)
    last[2, 3] = 1.0
    for img in images[1:]:
        cur = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        p0 = cv2.goodFeaturesToTrack(prev, 800, 0.01, 7)
        rel = last
        if p0 is not None and len(p0) >= 8:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=(21, 21), maxLevel=3)
            ok = st.ravel() == 1
            a, b = p0[ok].reshape(-1, 2), p1[ok].reshape(-1, 2)
            if len(a) >= 8 and np.median(np.linalg.norm(a - b, axis=1)) > 0.3:
                try:
                    E, inl = cv2.findEssentialMat(b, a, K, cv2.RANSAC, 0.999, 1.0)
                    if E is not None and E.shape == (3, 3):
                        # points1 = current, points2 = previous: X_prev = R X_cur + t
                        n, R, t, _ = cv2.recoverPose(E, b, a, K, mask=inl)
                        # a 5-point fit that turns > 20 deg in one frame (15 fps) is an
                        # outlier: keep the last motion instead
                        if n >= 8 and np.degrees(np.linalg.norm(so3_log(R))) < 20:
                            rel = make_T(R, t.ravel() / (np.linalg.norm(t) + 1e-12))
                except cv2.error:  # degenerate geometry (e.g. no parallax): keep the last motion
                    pass
        T.append(T[-1] @ rel)
        last = rel
        prev = cur
    return np.stack(T)


STILL_M = 1e-3  # a true step below this (m/frame) is standing still


def step_response(pred: np.ndarray, true: np.ndarray) -> dict:
    """Does the step length follow the speed? ``pred``, ``true``: step lengths
    per frame. Their correlation and the least-squares slope of predicted on
    true in the estimate's own unit (divided by its mean ratio to the truth:
    1 = follows the speed, 0 = a constant step, a learned speed prior); None
    where the true speed does not change (a constant-speed drive: nothing to
    follow). Also the median predicted step while the camera stands still and
    while it moves."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    moving = true > STILL_M
    varies = true.std() > 0.05 * max(float(true.mean()), 1e-12)
    corr = slope = None
    if varies:
        corr = float(np.corrcoef(pred, true)[0, 1]) if pred.std() > 0 else 0.0
        tc = true - true.mean()
        ratio = float(pred[moving].sum() / max(true[moving].sum(), 1e-12))
        slope = float((tc * (pred - pred.mean())).sum() / max((tc * tc).sum(), 1e-12)) / max(ratio, 1e-12)
    return {
        "step_corr": corr,
        "step_slope": slope,
        "pred_still_m": float(np.median(pred[~moving])) if (~moving).any() else None,
        "pred_moving_m": float(np.median(pred[moving])) if moving.any() else None,
        "true_moving_m": float(np.median(true[moving])) if moving.any() else None,
        "still_frames": int((~moving).sum()),
    }


RESPONSE_KEYS = ("rot_std_ratio", "rot_corr", "trans_dir_cos", "step_corr", "step_slope")


def pose_response(T_est: np.ndarray, T_gt: np.ndarray) -> dict:
    """Does the model respond to the images? Per-frame relative rotations
    (rotation vectors, deg) of the estimate against the truth: their spread
    ratio (0 = a constant output, 1 = as lively as the truth) and correlation;
    the mean cosine between estimated and true translation directions; the
    step length against the speed (``step_response``'s correlation and slope,
    None where the speed is constant)."""

    def rel(T):
        S = relative_steps(T)
        return np.degrees([so3_log(R) for R in S[:, :3, :3]]), S[:, :3, 3]

    (we, te), (wg, tg) = rel(T_est), rel(T_gt)
    live = wg.std(0) > 1e-3  # axes the truth turns about
    # per-axis deviations from the mean rotation rate: a constant output has none
    a, b = (we[:, live] - we[:, live].mean(0)).ravel(), (wg[:, live] - wg[:, live].mean(0)).ravel()
    lively = b.std() > 1e-12 and a.std() > 1e-6 * b.std()  # rounding noise is no response
    corr = float(np.corrcoef(a, b)[0, 1]) if lively else 0.0
    cos = np.sum(te * tg, 1) / np.maximum(np.linalg.norm(te, axis=1) * np.linalg.norm(tg, axis=1), 1e-12)
    steps = step_response(np.linalg.norm(te, axis=1), np.linalg.norm(tg, axis=1))
    return {
        "rot_std_ratio": float(a.std() / max(b.std(), 1e-12)),
        "rot_corr": corr,
        "trans_dir_cos": float(cos.mean()),
        "step_corr": steps["step_corr"],
        "step_slope": steps["step_slope"],
    }


def rpe_t_parts(T_est: np.ndarray, T_gt: np.ndarray, t: np.ndarray) -> dict:
    """Where the translation error comes from: RPE_t (Sim(3), gap 1) of the
    estimate rebuilt with the true step lengths (what is left is direction
    error) and with the true step directions (length error)."""
    Sg, Se = relative_steps(T_gt), relative_steps(T_est)
    ng = np.linalg.norm(Sg[:, :3, 3], axis=1, keepdims=True)
    ne = np.linalg.norm(Se[:, :3, 3], axis=1, keepdims=True)
    true_len, true_dir = Se.copy(), Sg.copy()
    true_len[:, :3, 3] = Se[:, :3, 3] / np.maximum(ne, 1e-12) * ng
    true_dir[:, :3, 3] = Sg[:, :3, 3] / np.maximum(ng, 1e-12) * ne
    score = lambda T: evaluate(t, T_gt, t, T, "sim3", deltas=(1,), max_diff=1e-6)["rpe_t"]  # noqa: E731
    return {
        "true_length": score(compose_steps(T_est[0], true_len)),
        "true_direction": score(compose_steps(T_gt[0], true_dir)),
    }


def gt_cam_points(cam: SimCamera, i: int) -> np.ndarray:
    """Ground-truth points of frame i's pixels in its camera frame ``[H, W, 3]``
    (NaN where no surface); ``cam.poses[i]`` places them in the world."""
    depth = cam.frame_with_gt(i)["depth"]
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    X = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T * depth[..., None]
    X[depth <= 0] = np.nan
    return X


CONF_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7)


def conf_ranking(
    rel_err: np.ndarray, conf: np.ndarray, fractions=(0.25, 0.5), thresholds=CONF_THRESHOLDS, good: float = 0.1
) -> dict:
    """How well the confidence ranks pixels by their point error: the mean
    relative error of all pixels, of the most confident fraction, and of the
    best fraction by the true error (the oracle). A confidence that knows
    nothing gives ``top ~ all``; a perfect one ``top = oracle``. Pixels with
    no true surface (sky) count as error 1 (a point there is wrong).

    ``by_threshold``: what a map that keeps ``conf >= c`` (``run --conf c``)
    gets: the fraction of pixels kept, their mean error, and the fraction of
    them within ``good`` of the truth (key ``"c"`` as printed)."""
    e, c = np.asarray(rel_err, np.float64).ravel(), np.asarray(conf, np.float64).ravel()
    order, best = np.argsort(-c, kind="stable"), np.sort(e)
    out = {"all": float(e.mean()), "all_good": float((e < good).mean())}
    for f in fractions:
        n = max(1, int(round(f * len(e))))
        out[f"top{int(100 * f)}"] = float(e[order[:n]].mean())
        out[f"oracle{int(100 * f)}"] = float(best[:n].mean())
    by = {}
    for t in thresholds:
        k = c >= t
        n = int(k.sum())
        by[f"{t:g}"] = {
            "kept": n / max(1, len(c)),
            "error": float(e[k].mean()) if n else None,
            "good": float((e[k] < good).mean()) if n else None,
        }
    out["by_threshold"] = by
    return out


def evaluate_sequence(
    model_dir,
    scene: str,
    traj: str,
    n_frames: int,
    seed: int,
    width: int = 504,
    height: int = 280,
    vo: bool = True,
    recon_every: int = 0,
    refiner: bool = True,
    fps: float = 15.0,
    track_refine: str | None = None,
    step_smooth_s: float | None = None,
    fov_deg: float = 70.0,
    track_scale: int = 1,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    focal: str = "camera",
    full_view: bool | str = "auto",
) -> dict:
    """One held-out sequence (``fps``: the camera's rate; the published
    table is at 15; ``width``, ``height``, ``fov_deg``: the simulated camera,
    which the SDK fits to the package's input as it fits any camera).
    ``recon_every=n`` also scores the dense points of every n-th frame
    (rendered at the package resolution so pixels correspond).
    ``track_refine``: the SDK's track refinement mode (None: off) at
    ``track_scale`` (``TrackConfig.max_scale``), ``track_direction``,
    ``track_window`` and ``window_scale`` (``TrackConfig.direction``,
    ``window_frames``, ``window_scale_tau_s``; ``full_view``:
    ``TrackConfig.full_view``); ``step_smooth_s``: the SDK's
    step-length filter (None: off); ``focal``: ``FOCAL_MODES`` ("camera":
    the simulated camera's focal for the SDK, ``focal_px``)."""
    if recon_every:
        pkg = load_package(model_dir)
        width, height = pkg.width, pkg.height
    check_focal_mode(focal)
    cam = SimCamera(scene, traj, n_frames=n_frames, width=width, height=height, seed=seed, fps=fps, fov_deg=fov_deg)
    images = [f.image for f in cam]
    T_gt = cam.poses
    t = cam.times
    pred_pts = []
    with StreamingReconstructor(
        model_dir,
        pose_only=not recon_every,
        dense_every=max(1, recon_every),
        refiner=refiner,
        track_refine=track_setting(track_refine, track_scale, track_direction, track_window, window_scale, full_view),
        step_smooth_s=step_smooth_s,
        focal_px=cam.focal_px if focal == "camera" else None,
    ) as rec:
        T_est = []
        for i, (img, ti) in enumerate(zip(images, t, strict=True)):
            r = rec.step(img, timestamp=float(ti))
            T_est.append(r.T_world_cam)
            if recon_every and r.points_cam is not None:
                pred_pts.append((i, r.points_cam, r.conf))
        T_est = np.stack(T_est)
        fps_ms = rec.graph_latency_ms()
        units = rec.package.units
        counts = {k: int(rec.stats[k]) for k in TRACK_COUNTS}
    keep = ("ate_rmse", "rpe_t", "rpe_r", "scale")
    row = {"scene": scene, "trajectory": traj, "seed": seed, "frames": n_frames, "fps": fps, "latency_ms": fps_ms}
    if track_refine:
        row.update(counts)
    for name, T in (("model", T_est), ("constant_velocity", constant_velocity(T_gt))) + (
        (("classical_vo", classical_vo(images, cam.K)),) if vo else ()
    ):
        r = evaluate(t, T_gt, t, T, "sim3", deltas=(1,), max_diff=1e-6)
        row[name] = {k: r[k] for k in keep}
        row[name]["response"] = pose_response(T, T_gt)
    row["model"]["rpe_t_parts"] = rpe_t_parts(T_est, T_gt, t)
    if units == "metric":  # metres out of the model: also scored without the scale fit
        row["model"]["ate_se3"] = evaluate(t, T_gt, t, T_est, "se3", deltas=(1,), max_diff=1e-6)["ate_rmse"]
    if pred_pts:
        from abot_eval.recon_metrics import recon_metrics

        # local point maps placed by the estimated trajectory, against the true surface
        # (each dense frame's depth rendered once: its camera points serve both scores)
        gt_cam = [gt_cam_points(cam, i).reshape(-1, 3) for i, _, _ in pred_pts]
        P = np.concatenate([(p @ T_est[i][:3, :3].T + T_est[i][:3, 3]).reshape(-1, 3) for i, p, _ in pred_pts])
        G = np.concatenate(
            [g @ T_gt[i][:3, :3].T + T_gt[i][:3, 3] for (i, _, _), g in zip(pred_pts, gt_cam, strict=True)]
        )
        ok = np.isfinite(G).all(1)
        m = recon_metrics(
            P[ok], G[ok], threshold=0.05 * float(np.nanmedian(np.linalg.norm(G - T_gt[0][:3, 3], axis=1)))
        )
        row["recon"] = {
            k: m[k] for k in ("chamfer", "accuracy", "completeness", "f1", "precision", "recall", "threshold", "scale")
        }
        # the confidence, scored per pixel in each frame's own camera frame:
        # relative point error after one median scale per frame (relative-unit
        # models answer up to scale), capped at 1; sky pixels count as 1
        errs, confs = [], []
        for (_, p, c), g in zip(pred_pts, gt_cam, strict=True):
            p = p.reshape(-1, 3).astype(np.float64)
            ok = np.isfinite(g).all(1) & np.isfinite(p).all(1)
            s = np.median(g[ok, 2]) / max(np.median(p[ok, 2]), 1e-9) if ok.any() else 1.0
            e = np.ones(len(g))
            e[ok] = np.minimum(np.linalg.norm(s * p[ok] - g[ok], axis=1) / np.linalg.norm(g[ok], axis=1), 1.0)
            errs.append(e)
            confs.append(np.asarray(c, np.float64).ravel())
        row["recon"]["conf_ranking"] = conf_ranking(np.concatenate(errs), np.concatenate(confs))
    return row


def heldout_table(
    model_dir,
    n_frames: int = 150,
    seeds: int = 1,
    vo: bool = True,
    sequences=HELDOUT,
    recon_every: int = 0,
    refiner: bool = True,
    fps: float = 15.0,
    track_refine: str | None = None,
    seed_base: int = HELDOUT_SEED_BASE,
    step_smooth_s: float | None = None,
    camera: tuple[int, int, float] | None = None,
    track_scale: int = 1,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    focal: str = "camera",
    full_view: bool | str = "auto",
) -> dict:
    """Sequence ``k``'s seed ``s`` is ``seed_base + 100 k + s``; the published
    table is the default ``sequences`` from ``HELDOUT_SEED_BASE``. ``camera``:
    ``(width, height, hfov_deg)`` of the simulated camera (default 504x280 at 70
    degrees, the model's own aspect; e.g. ``(620, 188, 81)``: KITTI's). A lower
    base scores other seeds (validation: 500 is outside both ranges)."""
    if seed_base < TRAIN_SEEDS[1] and seed_base + 100 * len(sequences) > TRAIN_SEEDS[0]:
        raise ValueError(f"{seed_base=} overlaps the training seeds {TRAIN_SEEDS}; pick one outside them")
    rows = []
    for k, (scene, traj) in enumerate(sequences):
        for s in range(seeds):
            rows.append(
                evaluate_sequence(
                    model_dir,
                    scene,
                    traj,
                    n_frames,
                    seed_base + 100 * k + s,
                    vo=vo,
                    recon_every=recon_every,
                    refiner=refiner,
                    fps=fps,
                    track_refine=track_refine,
                    step_smooth_s=step_smooth_s,
                    track_scale=track_scale,
                    track_direction=track_direction,
                    track_window=track_window,
                    window_scale=window_scale,
                    focal=focal,
                    full_view=full_view,
                    **({"width": camera[0], "height": camera[1], "fov_deg": camera[2]} if camera else {}),
                )
            )
    methods = [m for m in ("model", "constant_velocity", "classical_vo") if m in rows[0]]
    mean = {m: {k: float(np.mean([r[m][k] for r in rows])) for k in ("ate_rmse", "rpe_t", "rpe_r")} for m in methods}
    for m in methods:
        # the step keys: over the sequences whose speed changes (None if none does)
        vals = {k: [r[m]["response"][k] for r in rows if r[m]["response"][k] is not None] for k in RESPONSE_KEYS}
        mean[m]["response"] = {k: float(np.mean(v)) if v else None for k, v in vals.items()}
    mean["model"]["rpe_t_parts"] = {
        k: float(np.mean([r["model"]["rpe_t_parts"][k] for r in rows])) for k in ("true_length", "true_direction")
    }
    if all("recon" in r for r in rows):
        cr = [r["recon"]["conf_ranking"] for r in rows]
        mean["model"]["conf_ranking"] = {k: float(np.mean([c[k] for c in cr])) for k in cr[0] if k != "by_threshold"}

        # per threshold: the mean over sequences (error and good over those that kept any pixel)
        def mean_of(t: str, k: str) -> float | None:
            v = [c["by_threshold"][t][k] for c in cr if c["by_threshold"][t][k] is not None]
            return float(np.mean(v)) if v else None

        mean["model"]["conf_ranking"]["by_threshold"] = {
            t: {k: mean_of(t, k) for k in ("kept", "error", "good")} for t in cr[0]["by_threshold"]
        }
    beats_cv = {k: mean["model"][k] < mean["constant_velocity"][k] for k in ("ate_rmse", "rpe_t", "rpe_r")}
    return {
        "model_dir": str(model_dir),
        "units": load_package(model_dir, verify_checksums=False).units,
        "refiner": refiner,
        "track_refine": track_refine,
        "track_scale": track_scale if track_refine else None,
        "track_direction": track_direction if track_refine else None,
        "track_window": track_window if track_refine else None,
        "window_scale": window_scale if track_refine else None,
        "full_view": full_view if track_refine else None,
        "focal": focal,
        "step_smooth_s": step_smooth_s,
        "seed_base": seed_base,
        "camera": list(camera) if camera else None,
        "sequences": [f"{sc}:{tr}" for sc, tr in sequences],
        "rows": rows,
        "mean": mean,
        "model_beats_constant_velocity": beats_cv,
    }
