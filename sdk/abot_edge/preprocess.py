"""Frame checks and conversion to the package resolution.

Two ways to fit a frame of any size to the model's ``H x W`` input
(``FITS``; a package names its own in the manifest, ``input_fit``):

- ``cover``: scale until the frame covers ``H x W`` (aspect kept), then
  centre-crop; no padding at any aspect. Training fits its frames, depth and
  intrinsics with the same functions (``fit_geometry``).
- ``width``: resize to width ``W`` (aspect kept), then centre-crop or pad
  vertically with the frame's mean colour (the paper's; packages without
  ``input_fit`` were trained this way).
"""

from __future__ import annotations

import cv2
import numpy as np

from .errors import InputError

COLORS = ("rgb", "bgr", "gray")
FITS = ("cover", "width")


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


def fit_geometry(h: int, w: int, H: int, W: int, fit: str = "cover") -> tuple[float, int, int, int, int]:
    """How a ``h x w`` frame maps onto the ``H x W`` input:
    ``(scale, new_h, new_w, x0, y0)``: resize by ``scale`` to ``new_h x new_w``,
    then take the window at ``(x0, y0)`` (negative: pad by that much)."""
    if fit not in FITS:
        raise ValueError(f"unknown {fit=}; one of {FITS}")
    if fit == "cover":
        s = max(H / h, W / w)
        new_h, new_w = max(H, int(round(h * s))), max(W, int(round(w * s)))
    else:
        s = W / w
        new_h, new_w = max(1, int(round(h * s))), W
    return s, new_h, new_w, (new_w - W) // 2, (new_h - H) // 2


def fit_intrinsics(K_px: np.ndarray, h: int, w: int, H: int, W: int, fit: str = "cover") -> np.ndarray:
    """The intrinsics ``[3, 3]`` of a ``h x w`` camera after ``fit_to`` (pixel
    centres at +0.5, so a resize scales the principal point exactly)."""
    _, new_h, new_w, x0, y0 = fit_geometry(h, w, H, W, fit)
    sx, sy = new_w / w, new_h / h
    K = np.array(K_px, dtype=np.float64, copy=True)
    K[0, 0], K[0, 2] = K[0, 0] * sx, K[0, 2] * sx - x0
    K[1, 1], K[1, 2] = K[1, 1] * sy, K[1, 2] * sy - y0
    return K


def fit_depth(depth: np.ndarray, H: int, W: int, fit: str = "cover") -> np.ndarray:
    """A depth map ``[h, w]`` fitted like its frame (nearest: no depth is
    invented across edges; padding is 0 = invalid)."""
    h, w = depth.shape[:2]
    _, new_h, new_w, x0, y0 = fit_geometry(h, w, H, W, fit)
    d = cv2.resize(depth.astype(np.float32), (new_w, new_h), interpolation=cv2.INTER_NEAREST)
    return _window(d, H, W, x0, y0, 0.0)


def _window(img: np.ndarray, H: int, W: int, x0: int, y0: int, fill) -> np.ndarray:
    if x0 >= 0 and y0 >= 0:
        return np.ascontiguousarray(img[y0 : y0 + H, x0 : x0 + W])
    out = np.empty((H, W, *img.shape[2:]), img.dtype)
    out[:] = fill
    ys, xs = max(0, y0), max(0, x0)
    oy, ox = max(0, -y0), max(0, -x0)
    hh, ww = min(H - oy, img.shape[0] - ys), min(W - ox, img.shape[1] - xs)
    out[oy : oy + hh, ox : ox + ww] = img[ys : ys + hh, xs : xs + ww]
    return out


def fit_resize(img: np.ndarray, H: int, W: int, fit: str = "cover") -> tuple[np.ndarray, int, int]:
    """The resize step of ``fit_to`` alone: the whole frame at the scale the
    ``H x W`` input takes it, and where the input's window is in it
    ``(x0, y0)`` (negative: the input pads)."""
    h, w = img.shape[:2]
    _, new_h, new_w, x0, y0 = fit_geometry(h, w, H, W, fit)
    if (new_h, new_w) != (h, w):
        interp = cv2.INTER_AREA if new_w < w else cv2.INTER_LINEAR
        img = cv2.resize(img, (new_w, new_h), interpolation=interp)
    return img, x0, y0


def fit_to(img: np.ndarray, H: int, W: int, fit: str = "width") -> np.ndarray:
    """``[h, w, 3]`` -> ``[H, W, 3]`` float32 the way ``fit`` says (``FITS``)."""
    if fit == "cover":
        img, x0, y0 = fit_resize(img, H, W, fit)
        return _window(img, H, W, x0, y0, 0).astype(np.float32, copy=False)
    if fit != "width":
        raise ValueError(f"unknown {fit=}; one of {FITS}")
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
