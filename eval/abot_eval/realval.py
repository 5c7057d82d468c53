"""Validation on real recordings (dataset layouts with ground truth): a model
package alone and through ``run``'s pipeline (KLT tracks + the step-length
filter, the package's own defaults), against constant-velocity
extrapolation of the first true step and classical VO (``heldout.classical_vo``
on the full-resolution undistorted frames with the layout's intrinsics).

A recording whose true camera barely moves (``STILL_SPREAD_M``) is scored by
how far each estimate wanders from its start instead: a Sim(3) fit of a still
trajectory means nothing.
"""

from __future__ import annotations

import logging

import numpy as np
from abot_devices.datasets import open_layout
from abot_edge import StreamingReconstructor
from abot_edge.tracks import WINDOW_FRAMES, track_setting
from abot_eval.metrics import constant_velocity, evaluate

from .heldout import TRACK_COUNTS, check_focal_mode, classical_vo, pose_response

log = logging.getLogger(__name__)
STILL_SPREAD_M = 0.02  # a true path that stays within this of its start is a still camera
KEEP = ("ate_rmse", "rpe_t", "rpe_r", "scale")
METHODS = ("model", "pipeline", "constant_velocity", "classical_vo")


def _stream(
    model_dir,
    images,
    t,
    pipeline: bool,
    track_scale: int = 1,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    focal_px: float | None = None,
    full_view: bool | str = "auto",
) -> tuple[np.ndarray, dict]:
    """The poses ``[N, 4, 4]`` of the model alone or of ``run``'s pipeline,
    and the pipeline's ``TRACK_COUNTS`` (frames the tracks fell back on, were
    anchored by PnP, set the direction, were lifted on the window's depth)
    with the gain the window's scale ended on (None: off or never measured);
    empty for the model alone."""
    if pipeline:
        tracks = track_setting("direction", track_scale, track_direction, track_window, window_scale, full_view)
        kw = {"track_refine": tracks, "step_smooth_s": "auto", "focal_px": focal_px}
    else:
        kw = {"track_refine": None}
    with StreamingReconstructor(model_dir, pose_only=not pipeline, **kw) as rec:
        T = np.stack([rec.step(img, timestamp=float(ti)).T_world_cam for img, ti in zip(images, t, strict=True)])
        if not pipeline:
            return T, {}
        counts = {k: int(rec.stats[k]) for k in TRACK_COUNTS}
        return T, {**counts, "window_scale_gain": rec.window_scale_gain(), "track_whole_view": rec.track_whole_view}


def crop_to_aspect(images: list[np.ndarray], K: np.ndarray, aspect: float) -> tuple[list[np.ndarray], np.ndarray]:
    """The frames centre-cropped to ``width / height = aspect`` (rows off the
    top and bottom of a narrower frame, columns off the sides of a wider
    one) and their intrinsics with the principal point moved: a recording
    seen by a camera of another shape (e.g. 3.3 for KITTI's 1241x376) with
    the same focal and real pixels."""
    if not (np.isfinite(aspect) and 0.2 <= aspect <= 10):
        raise ValueError(f"aspect={aspect!r}: a width / height between 0.2 and 10")
    shapes = {im.shape[:2] for im in images}
    if len(shapes) != 1:
        raise ValueError(f"frames of {len(shapes)} sizes ({sorted(shapes)}): one size to crop to an aspect")
    h, w = shapes.pop()
    K = np.array(K, np.float64, copy=True)
    if w / h < aspect:
        nh = max(1, int(round(w / aspect)))
        y0 = (h - nh) // 2
        K[1, 2] -= y0
        return [np.ascontiguousarray(im[y0 : y0 + nh]) for im in images], K
    nw = max(1, int(round(h * aspect)))
    x0 = (w - nw) // 2
    K[0, 2] -= x0
    return [np.ascontiguousarray(im[:, x0 : x0 + nw]) for im in images], K


def wander(T: np.ndarray) -> dict:
    """How far a trajectory moves from its first pose: the largest distance and the final one (m)."""
    d = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1)
    return {
        "max_m": float(d.max()),
        "final_m": float(d[-1]),
        "path_m": float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()),
    }


def validate_recording(
    model_dir,
    spec: str,
    name: str | None = None,
    vo: bool = True,
    track_scale: int = 1,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    focal: str = "camera",
    full_view: bool | str = "auto",
    aspect: float | None = None,
) -> dict:
    """One recording ``DIR[@A:B]``: every method's Sim(3) ATE / RPE_t / RPE_r
    (gap 1) and scale, or for a still camera how far each wanders.
    ``aspect``: each frame centre-cropped to that width / height first
    (``crop_to_aspect``)."""
    seq = open_layout(spec)
    if not seq.has_gt:
        raise ValueError(f"{spec!r}: the {seq.layout} recording has no ground truth to validate against")
    ok = np.isfinite(seq.poses).all(axis=(1, 2))
    idx = np.flatnonzero(ok)
    images, skipped = [], 0
    for i in idx:
        img = seq.image(int(i))
        if img is None:
            skipped += 1
            continue
        images.append((int(i), img))
    idx = np.array([i for i, _ in images])
    imgs = [im for _, im in images]
    t = seq.t_ns[idx] * 1e-9
    T_gt = seq.poses[idx]
    K_px = seq.K_px
    if aspect is not None:
        imgs, K_px = crop_to_aspect(imgs, K_px, aspect)
    est = {"model": _stream(model_dir, imgs, t, False)[0]}
    kw = {"track_window": track_window, "window_scale": window_scale, "full_view": full_view}
    kw["focal_px"] = seq.focal_px if check_focal_mode(focal) == "camera" else None
    est["pipeline"], counts = _stream(model_dir, imgs, t, True, track_scale, track_direction, **kw)
    est["constant_velocity"] = constant_velocity(T_gt)
    if vo:
        est["classical_vo"] = classical_vo(imgs, K_px)
    row = {
        "name": name or spec,
        "spec": spec,
        "layout": seq.layout,
        "frames": len(idx),
        "frames_without_pose": int((~ok).sum()),
        "unreadable": skipped,
        "size": list(imgs[0].shape[:2]) if imgs else None,
        "fps": seq.fps,
        "gt_spread_m": wander(T_gt)["max_m"],
        **counts,
    }
    row["still"] = row["gt_spread_m"] < STILL_SPREAD_M
    for m, T in est.items():
        if row["still"]:
            if m in ("model", "pipeline"):
                row[m] = {"moved": wander(T)}
            continue
        r = evaluate(t, T_gt, t, T, "sim3", deltas=(1,), max_diff=1e-6)
        row[m] = {k: r[k] for k in KEEP}
        row[m]["response"] = pose_response(T, T_gt)
        if m in ("model", "pipeline"):
            row[m]["ate_se3"] = evaluate(t, T_gt, t, T, "se3", deltas=(1,), max_diff=1e-6)["ate_rmse"]
    if row["still"]:
        row["gt_moved"] = wander(T_gt)
    return row


def validate(
    model_dir,
    recordings: list[tuple[str, str]],
    vo: bool = True,
    progress=None,
    track_scale: int = 1,
    track_direction: str = "tracks",
    track_window: int = WINDOW_FRAMES,
    window_scale: float = 0.0,
    focal: str = "camera",
    full_view: bool | str = "auto",
    aspect: float | None = None,
) -> dict:
    """Every ``(name, spec)`` recording; ``targets`` says which of the
    project's bars each moving recording meets. ``track_scale``,
    ``track_direction``, ``track_window``, ``window_scale``, ``full_view``:
    the pipeline's ``TrackConfig.max_scale``, ``direction``,
    ``window_frames``, ``window_scale_tau_s`` and ``full_view``; ``aspect``:
    every frame centre-cropped to that width / height (``crop_to_aspect``)."""
    rows = []
    kw = {"track_window": track_window, "window_scale": window_scale, "focal": check_focal_mode(focal)}
    kw["full_view"], kw["aspect"] = full_view, aspect
    for name, spec in recordings:
        rows.append(validate_recording(model_dir, spec, name, vo, track_scale, track_direction, **kw))
        if progress is not None:
            progress(rows[-1])
    return {
        "model_dir": str(model_dir),
        "track_scale": track_scale,
        "track_direction": track_direction,
        "track_window": track_window,
        "window_scale": window_scale,
        "focal": focal,
        "full_view": full_view,
        "aspect": aspect,
        "recordings": rows,
        "targets": targets(rows),
    }


def targets(rows: list[dict]) -> dict:
    """The bars per recording: the model alone beats constant velocity on all
    three metrics and classical VO on RPE_r; the pipeline beats classical VO
    on ATE; the Sim(3) scale of both within 0.67-1.5; a still camera's
    pipeline moves under 2 cm."""
    out = {}
    for r in rows:
        if r["still"]:
            out[r["name"]] = {"pipeline_still_under_2cm": r["pipeline"]["moved"]["max_m"] < 0.02}
            continue
        m, p, cv = r["model"], r["pipeline"], r["constant_velocity"]
        t = {f"model_beats_cv_{k}": m[k] < cv[k] for k in ("ate_rmse", "rpe_t", "rpe_r")}
        if "classical_vo" in r:
            t["model_beats_vo_rpe_r"] = m["rpe_r"] < r["classical_vo"]["rpe_r"]
            t["pipeline_beats_vo_ate"] = p["ate_rmse"] < r["classical_vo"]["ate_rmse"]
        t["model_rpe_r_under_0.5"] = m["rpe_r"] < 0.5
        t["scale_within_0.67_1.5"] = all(0.67 <= x["scale"] <= 1.5 for x in (m, p))
        out[r["name"]] = t
    return out


def markdown(report: dict) -> str:
    """The report as the model card's table: Sim(3) ATE m / RPE_t m / RPE_r deg per frame / scale."""
    lines = [
        "| recording | model alone | run's pipeline | constant velocity | classical VO |",
        "|---|---|---|---|---|",
    ]
    for r in report["recordings"]:
        if r["still"]:
            cells = [f"moved {r[m]['moved']['max_m']:.3f} m" for m in ("model", "pipeline")] + ["", ""]
        else:
            cells = []
            for m in METHODS:
                if m not in r:
                    cells.append("")
                    continue
                x = r[m]
                cells.append(f"{x['ate_rmse']:.3f} / {x['rpe_t']:.4f} / {x['rpe_r']:.2f} / {x['scale']:.2f}")
        lines.append(f"| {r['name']} ({r['frames']} frames) | " + " | ".join(cells) + " |")
    return "\n".join(lines)
