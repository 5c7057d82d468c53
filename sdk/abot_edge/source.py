"""The source protocol: an iterator of ``Frame``s with open/close."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # RGB uint8 [H, W, 3]
    t_ns: int  # capture time, nanoseconds (container / device clock)
    index: int  # frame number at the source (gaps = frames the source dropped)


class FrameSource:
    """Base class: ``with source: for frame in source: ...``. ``focal_px``:
    the frames' focal length in pixels where the source knows its camera
    (a dataset's intrinsics, a calibration, the simulator's camera), else
    None; ``intrinsics``: the frames' pinhole ``K`` ``[3, 3]`` there."""

    stats: dict
    intrinsics: np.ndarray | None = None

    @property
    def focal_px(self) -> float | None:
        K = self.intrinsics
        return None if K is None else float(K[0, 0])

    def open(self) -> FrameSource:
        return self

    def close(self) -> None:
        pass

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def __iter__(self):
        raise NotImplementedError
