"""Frame checks and conversion to the package resolution (paper: resize to the
target width, then centre-crop or mean-colour-pad vertically)."""

from __future__ import annotations

import cv2
import numpy as np

from .errors import InputError

COLORS = ("rgb", "bgr", "gray")


def to_rgb_float(image, color: str = "rgb") -> np.ndarray:
    """Validate a frame and return RGB float32 in [0, 1], ``[h, w, 3]``.

    Accepts uint8 or uint16 (scaled by their range) or float in [0, 1];
    ``HxW``, ``HxWx1`` (grayscale) or ``HxWx3``/``HxWx4`` (alpha dropped).
    """
    if color not in COLORS:
        raise ValueError(f"unknown {color=}; one of {COLORS}")
    if image is None:
        raise InputError("frame is None (the source returned no image)")
    img = np.asarray(image)
    if img.size == 0:
        raise InputError(f"frame is empty (shape {img.shape})")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    elif not (img.ndim == 3 and img.shape[2] == 3):
        raise InputError(f"frame has shape {img.shape}; expected HxW, HxWx1, HxWx3 or HxWx4")
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise InputError(f"frame of {img.shape[1]}x{img.shape[0]} px is too small")
    if img.dtype == np.uint8:
        out = img.astype(np.float32) * (1.0 / 255.0)
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) * (1.0 / 65535.0)
    elif img.dtype in (np.float32, np.float64, np.float16):
        out = img.astype(np.float32)
        if not np.isfinite(out).all():
            raise InputError("frame contains NaN or inf")
        lo, hi = float(out.min()), float(out.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise InputError(f"float frame must be in [0, 1]; found range [{lo:.3g}, {hi:.3g}]")
        out = np.clip(out, 0.0, 1.0)
    else:
        raise InputError(f"frame dtype {img.dtype} not supported; use uint8, uint16 or float32 in [0, 1]")
    if color == "bgr":
        out = out[..., ::-1]
    return out


def fit_to(img: np.ndarray, H: int, W: int) -> np.ndarray:
    """``[h, w, 3]`` float -> ``[H, W, 3]``: resize to width W keeping aspect,
    then centre-crop or pad (with the image's mean colour) to height H."""
    h, w = img.shape[:2]
    new_h = max(1, int(round(h * W / w)))
    if (h, w) != (new_h, W):
        interp = cv2.INTER_AREA if W < w else cv2.INTER_LINEAR
        img = cv2.resize(img, (W, new_h), interpolation=interp)
    if new_h > H:
        top = (new_h - H) // 2
        img = img[top : top + H]
    elif new_h < H:
        top = (H - new_h) // 2
        out = np.empty((H, W, 3), np.float32)
        out[:] = img.reshape(-1, 3).mean(0)
        out[top : top + new_h] = img
        img = out
    return np.ascontiguousarray(img, dtype=np.float32)
