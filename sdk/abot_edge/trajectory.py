"""Trajectory files: TUM, KITTI and EuRoC-csv readers (numpy only).

Every reader returns ``(timestamps [N] seconds, T_world_x [N, 4, 4])``;
KITTI files carry no time, so their timestamps are the frame index / 10 Hz.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .se3 import quat_xyzw_to_rot


def _rows(path: Path, sep=None) -> list[list[float]]:
    out = []
    for ln in Path(path).read_text().splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        try:
            out.append([float(x) for x in (ln.split(sep) if sep else ln.split())])
        except ValueError:
            raise InputError(f"{str(path)!r}: cannot parse line {ln[:60]!r}") from None
    if not out:
        raise InputError(f"{str(path)!r}: no poses")
    return out


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    rows = _rows(path)
    if any(len(r) < 8 for r in rows):
        raise InputError(f"{str(path)!r}: TUM lines need 8 values: t tx ty tz qx qy qz qw")
    ts = np.array([r[0] for r in rows])
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, r in enumerate(rows):
        T[i, :3, 3] = r[1:4]
        T[i, :3, :3] = quat_xyzw_to_rot(r[4:8])
    return ts, T


def read_kitti(path, rate_hz: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    rows = _rows(path)
    if any(len(r) != 12 for r in rows):
        raise InputError(f"{str(path)!r}: KITTI lines need 12 values (3x4 row-major)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = np.asarray(rows).reshape(-1, 3, 4)
    return np.arange(len(rows)) / rate_hz, T


def read_euroc_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC ground truth: ``t_ns, px, py, pz, qw, qx, qy, qz, ...`` (body in world)."""
    rows = _rows(path, sep=",")
    ts = np.array([r[0] for r in rows]) * 1e-9
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, r in enumerate(rows):
        T[i, :3, 3] = r[1:4]
        T[i, :3, :3] = quat_xyzw_to_rot([r[5], r[6], r[7], r[4]])
    return ts, T


def read_trajectory(path, fmt: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Read any supported file; ``fmt`` auto-detects by extension and columns."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{str(path)!r}: no such trajectory file")
    if fmt == "auto":
        if path.suffix == ".csv":
            fmt = "euroc"
        else:
            first = _rows(path)[0]
            fmt = "kitti" if len(first) == 12 else "tum"
    readers = {"tum": read_tum, "kitti": read_kitti, "euroc": read_euroc_csv}
    if fmt not in readers:
        raise ValueError(f"unknown {fmt=}; one of {sorted(readers)}")
    return readers[fmt](path)
