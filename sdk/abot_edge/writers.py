"""Trajectory and map writers. Streaming writers flush every frame, so a run
that is killed loses at most the frame in flight; whole-file outputs are
written to a temporary name and renamed, so they are never half-written."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .se3 import rot_to_quat_xyzw
from .trajectory import read_tum  # noqa: F401 - re-exported for writers' users

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"


def tum_line(T: np.ndarray, timestamp: float) -> str:
    """``t tx ty tz qx qy qz qw`` of a camera-to-world ``T``."""
    return f"{timestamp:.9f} " + " ".join(f"{v:.9g}" for v in (*T[:3, 3], *rot_to_quat_xyzw(T[:3, :3]))) + "\n"


def kitti_line(T: np.ndarray) -> str:
    """The 3x4 ``[R | t]`` row-major."""
    return " ".join(f"{v:.9g}" for v in T[:3, :4].reshape(-1)) + "\n"


class TrajectoryWriter:
    """TUM (``t tx ty tz qx qy qz qw``) and/or KITTI (3x4 row-major) lines."""

    def __init__(self, tum: str | Path | None = None, kitti: str | Path | None = None):
        self._tum = open(tum, "w", buffering=1) if tum else None  # noqa: SIM115 - closed in close()
        self._kitti = open(kitti, "w", buffering=1) if kitti else None  # noqa: SIM115
        if self._tum:
            self._tum.write(TUM_HEADER)
        self.n = 0

    def write(self, T_world_cam: np.ndarray, timestamp: float) -> None:
        T = np.asarray(T_world_cam, dtype=np.float64)
        if self._tum:
            self._tum.write(tum_line(T, timestamp))
            self._tum.flush()
        if self._kitti:
            self._kitti.write(kitti_line(T))
            self._kitti.flush()
        self.n += 1

    def close(self) -> None:
        for f in (self._tum, self._kitti):
            if f and not f.closed:
                f.flush()
                os.fsync(f.fileno())
                f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_trajectory(tum: str | Path, kitti: str | Path | None, t: np.ndarray, T_world_cam: np.ndarray) -> None:
    """A whole trajectory at once, in the formats ``TrajectoryWriter`` streams,
    each file written under a temporary name and renamed (never half a file).
    One write per file: cheap enough to redo after every loop closure."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    outs = [(Path(tum), TUM_HEADER + "".join(tum_line(T[k], t[k]) for k in range(len(T))))]
    if kitti is not None:
        outs.append((Path(kitti), "".join(kitti_line(Tk) for Tk in T)))
    for path, text in outs:
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY (opens in CloudCompare, MeshLab, open3d)."""
    path = Path(path)
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(pts)
    props = "property float x\nproperty float y\nproperty float z\n"
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        dtype += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    rec = np.empty(n, dtype=dtype)
    rec["x"], rec["y"], rec["z"] = pts.T
    if colors is not None:
        c = np.asarray(colors).reshape(-1, 3)
        c = (np.clip(c, 0, 1) * 255).astype(np.uint8) if c.dtype != np.uint8 else c
        rec["r"], rec["g"], rec["b"] = c.T
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{props}end_header\n"
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(header.encode())
        f.write(rec.tobytes())
    os.replace(tmp, path)
    return path


def write_frame_npz(out_dir: str | Path, result) -> Path:
    """One ``.npz`` per frame (index, timestamp, poses, dense outputs when present)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = {
        "index": np.int64(result.index),
        "T_world_cam": result.T_world_cam,
        "timestamp": np.float64(np.nan if result.timestamp is None else result.timestamp),
    }
    for k in ("T_prev_cur", "dw", "points_cam", "conf"):
        v = getattr(result, k)
        if v is not None:
            data[k] = v
    path = out_dir / f"{result.index:06d}.npz"
    tmp = out_dir / f".{result.index:06d}.tmp.npz"
    np.savez(tmp, **data)
    os.replace(tmp, path)
    return path
