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
        # this frame's voxels first (sums by bincount), then merged into the
        # sorted map: cost per frame grows with the frame, plus one copy of
        # the map only when the frame adds voxels
        ukeys, inv = np.unique(keys, return_inverse=True)
        n = len(ukeys)
        f_counts = np.bincount(inv, minlength=n).astype(np.int64)
        f_sums = np.stack([np.bincount(inv, weights=pts[:, k], minlength=n) for k in range(3)], 1)
        f_cols = np.stack([np.bincount(inv, weights=col[:, k], minlength=n) for k in range(3)], 1)
        pos = np.searchsorted(self.keys, ukeys)
        found = pos < len(self.keys)
        found[found] = self.keys[pos[found]] == ukeys[found]
        new = ~found
        if new.any():  # the grown arrays first, swapped in together: the map's arrays never disagree in length
            where = pos[new]
            grown = (
                np.insert(self.keys, where, ukeys[new]),
                np.insert(self.sums, where, f_sums[new], axis=0),
                np.insert(self.colors, where, f_cols[new], axis=0),
                np.insert(self.counts, where, f_counts[new]),
            )
            at = pos[found] + np.searchsorted(where, pos[found], side="right")  # the old voxels in the grown arrays
            self.keys, self.sums, self.colors, self.counts = grown
        else:
            at = pos[found]
        self.sums[at] += f_sums[found]
        self.colors[at] += f_cols[found]
        self.counts[at] += f_counts[found]
        return int(len(pts))

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.maximum(self.counts, 1)[:, None]
        return (self.sums / c).astype(np.float32), (self.colors / c).astype(np.float32)

    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes + self.colors.nbytes + self.counts.nbytes


class MapInserter:
    """``VoxelMap.insert`` on a thread of its own, so the map of frame t is
    built while the graphs of frame t+1 run (numpy's sorts and onnxruntime
    release the GIL). ``put`` hands over the frame's arrays (they must not
    be written afterwards; ``FrameResult``'s are fresh per frame); at most
    ``depth`` frames wait, then ``put`` waits: nothing is dropped. ``close``
    returns when every frame handed over is in the map and the thread has
    stopped. An insert that failed raises from the next call."""

    def __init__(self, vmap: VoxelMap, depth: int = 2):
        import queue
        import threading

        self.map = vmap
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="abot-map", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    self.map.insert(*item)
            except BaseException as e:  # noqa: BLE001 - handed to the caller on its next call
                self._error = e
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def put(self, points_world: np.ndarray, conf: np.ndarray, colors: np.ndarray | None = None) -> None:
        self._raise()
        if not self._thread.is_alive():
            raise RuntimeError("MapInserter.put() after close()")
        self._q.put((points_world, conf, colors))

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        self._raise()
