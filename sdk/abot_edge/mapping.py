"""Global point map: confidence-filtered world points in a voxel grid, so map
memory is bounded by the explored volume, never by the number of frames."""

from __future__ import annotations

import numpy as np


class VoxelMap:
    """Running mean position and colour per occupied voxel."""

    def __init__(
        self, voxel_size: float = 0.05, conf_threshold: float = 0.1, max_points_per_frame: int = 20000, seed: int = 0
    ):
        if voxel_size <= 0:
            raise ValueError(f"{voxel_size=} must be > 0")
        self.voxel_size = float(voxel_size)
        self.conf_threshold = conf_threshold
        self.max_points_per_frame = max_points_per_frame
        self._rng = np.random.default_rng(seed)
        self.keys = np.empty(0, np.int64)
        self.sums = np.empty((0, 3), np.float64)
        self.colors = np.empty((0, 3), np.float64)
        self.counts = np.empty(0, np.int64)
        # pixels offered / passing the confidence threshold, over all inserts
        self.pixels_seen = self.pixels_confident = 0

    def confident_fraction(self) -> float | None:
        """Share of the offered pixels at or above the confidence threshold (None before any)."""
        return self.pixels_confident / self.pixels_seen if self.pixels_seen else None

    def __len__(self) -> int:
        return len(self.keys)

    @staticmethod
    def _hash(ijk: np.ndarray) -> np.ndarray:
        # 21 bits per axis (+-1M voxels) packed into one int64
        ijk = np.clip(ijk + (1 << 20), 0, (1 << 21) - 1).astype(np.int64)
        return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]

    def insert(self, points_world: np.ndarray, conf: np.ndarray, colors: np.ndarray | None = None) -> int:
        pts = points_world.reshape(-1, 3)
        confident = conf.reshape(-1) >= self.conf_threshold
        self.pixels_seen += len(confident)
        self.pixels_confident += int(confident.sum())
        keep = confident & np.isfinite(pts).all(1)
        pts = pts[keep]
        col = colors.reshape(-1, 3)[keep] if colors is not None else np.zeros_like(pts)
        if len(pts) > self.max_points_per_frame:
            sel = self._rng.choice(len(pts), self.max_points_per_frame, replace=False)
            pts, col = pts[sel], col[sel]
        if not len(pts):
            return 0
        keys = self._hash(np.floor(pts / self.voxel_size))
        all_keys = np.concatenate([self.keys, keys])
        uniq, inv = np.unique(all_keys, return_inverse=True)
        sums = np.zeros((len(uniq), 3))
        cols = np.zeros((len(uniq), 3))
        counts = np.zeros(len(uniq), np.int64)
        old = len(self.keys)
        sums[inv[:old]] += self.sums
        cols[inv[:old]] += self.colors
        counts[inv[:old]] += self.counts
        np.add.at(sums, inv[old:], pts)
        np.add.at(cols, inv[old:], col)
        np.add.at(counts, inv[old:], 1)
        self.keys, self.sums, self.colors, self.counts = uniq, sums, cols, counts
        return int(len(pts))

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.maximum(self.counts, 1)[:, None]
        return (self.sums / c).astype(np.float32), (self.colors / c).astype(np.float32)

    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes + self.colors.nbytes + self.counts.nbytes
