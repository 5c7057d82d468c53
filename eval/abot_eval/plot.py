"""Trajectory plots drawn with OpenCV (a core dependency: no matplotlib needed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _to_px(xy: np.ndarray, lo: np.ndarray, scale: float, origin: tuple[int, int], height: int) -> np.ndarray:
    p = (xy - lo) * scale
    return np.stack([origin[0] + p[:, 0], origin[1] + height - p[:, 1]], 1).round().astype(np.int32)


def plot_trajectories(
    path: str | Path,
    gt: np.ndarray,
    est: np.ndarray,
    errors: np.ndarray | None = None,
    title: str = "",
    size: tuple[int, int] = (900, 900),
    rpe_r: np.ndarray | None = None,
) -> Path:
    """Top view (the two axes of largest extent) of the aligned estimate over
    the ground truth, and the per-frame error curves beneath it (ATE and,
    when given, the running RPE_r at gap 1)."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    both = np.concatenate([gt, est])
    ext = np.ptp(both, axis=0)
    ax = np.sort(np.argsort(ext)[-2:])
    top_h = int(H * 0.72) - 60
    lo = both[:, ax].min(0)
    span = np.maximum(np.ptp(both[:, ax], 0), 1e-9)
    scale = min((W - 80) / span[0], top_h / span[1])
    origin = (40, 40)
    for pts, col in ((gt, (40, 160, 40)), (est, (40, 40, 220))):
        px = _to_px(pts[:, ax], lo, scale, origin, top_h)
        cv2.polylines(img, [px], False, col, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 5, col, -1)
    names = "xyz"
    cv2.putText(
        img,
        f"{title}  top view ({names[ax[0]]}-{names[ax[1]]})",
        (40, 25),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.55,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(img, "ground truth", (W - 220, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 160, 40), 1, cv2.LINE_AA)
    cv2.putText(img, "estimate (aligned)", (W - 220, 80), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 40, 220), 1, cv2.LINE_AA)
    if errors is not None and len(errors) > 1:
        y0, h = int(H * 0.74), int(H * 0.22)
        cv2.rectangle(img, (40, y0), (W - 40, y0 + h), (200, 200, 200), 1)
        curves = [(errors, (180, 60, 0), "ATE per frame (max {:.3g})")]
        if rpe_r is not None and len(rpe_r) > 1:
            curves.append((rpe_r, (0, 140, 200), "running RPE_r, gap 1 (max {:.3g} deg)"))
        for k, (values, col, label) in enumerate(curves):
            v = np.asarray(values, float)
            xs = np.linspace(40, W - 40, len(v))
            ys = y0 + h - v / max(v.max(), 1e-12) * h
            cv2.polylines(img, [np.stack([xs, ys], 1).round().astype(np.int32)], False, col, 1, cv2.LINE_AA)
            cv2.putText(
                img, label.format(v.max()), (45, y0 + 15 + 17 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA
            )
    path = Path(path)
    cv2.imwrite(str(path), img)
    return path
