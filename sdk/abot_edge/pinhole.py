"""Pinhole helpers for the model's camera-frame point maps (principal point
at the image centre, the convention the model's points follow)."""

from __future__ import annotations

import numpy as np


def _centred_pixels(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates relative to the image centre (the principal point)."""
    return np.meshgrid(np.arange(W) + 0.5 - W / 2, np.arange(H) + 0.5 - H / 2)


# where the track solve's focal comes from (``StreamingReconstructor(focal_px=)``):
# the model's own point map, or the camera's intrinsics where a recording has them
FOCAL_MODES = ("model", "camera")


def focal_from_points(points: np.ndarray, mask: np.ndarray) -> float:
    """Least-squares focal length (pixels) of a camera-frame point map with
    the principal point at the image centre."""
    u, v = _centred_pixels(*points.shape[:2])
    z = points[..., 2]
    m = mask & (z > 1e-6)
    if m.sum() < 16:
        return float("nan")
    a, b = points[..., 0][m] / z[m], points[..., 1][m] / z[m]
    return float((u[m] * a + v[m] * b).sum() / max((a * a + b * b).sum(), 1e-12))


def points_on_rays(z: np.ndarray, focal: float) -> np.ndarray:
    """Camera-frame points from a depth map and a pinhole (principal point at
    the centre): the model's depth placed on the rays PnP assumes. (The
    model's own x, y scatter ~10 px off the rays of its fitted focal.)"""
    u, v = _centred_pixels(*z.shape)
    return np.stack([u / focal * z, v / focal * z, z], -1).astype(np.float32)
