"""OpenCV sources: video files, image folders, webcams (``webcam:N``), RTSP."""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import cv2
from abot_edge.errors import SourceError
from abot_edge.source import Frame, FrameSource

from .calibration import Calibrated, Calibration, Undistorter, load_calibration
from .datasets import imread_rgb

log = logging.getLogger(__name__)
IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}


def natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


CAMERA_INFO = "camera_info.yaml"  # beside a folder's images: their camera (abot-edge record writes it)


def _subfolder_hint(folder: Path) -> str:
    """Where a folder without images has sub-folders that hold some (a
    dataset layout missing the file that names it): what to do."""
    subs = sorted(
        d.name for d in folder.iterdir() if d.is_dir() and any(p.suffix.lower() in IMAGE_EXT for p in d.iterdir())
    )
    if not subs:
        return ""
    kitti = any(n in ("image_0", "image_1", "image_2", "image_3") for n in subs)
    need = " (a KITTI odometry folder needs its calib.txt beside image_N/, with a P0:/P2: row)" if kitti else ""
    return f"; its sub-folder(s) {', '.join(s + '/' for s in subs[:4])} do: pass one of them, or --layout{need}"


class FolderSource(FrameSource):
    """Images of a folder in natural order. Timestamps come from
    ``timestamps.txt`` (``name t_ns`` per line, written by ``abot-edge record``)
    when present, otherwise frame index / ``fps``. A ``camera_info.yaml``
    beside them (any ``load_calibration`` file; ``record`` writes one where
    the source knows its camera), or ``calibration`` given, is their camera:
    the frames are undistorted with it and ``focal_px`` is its pinhole's."""

    def __init__(self, folder: str | Path, fps: float = 30.0, calibration: Calibration | None = None):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SourceError(f"{str(self.folder)!r} is not a folder of images")
        self.files = sorted(
            (p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_EXT), key=lambda p: natural_key(p.name)
        )
        if not self.files:
            raise SourceError(
                f"{str(self.folder)!r} holds no images ({sorted(IMAGE_EXT)}){_subfolder_hint(self.folder)}"
            )
        self.fps = fps
        self.t_ns = {}
        ts = self.folder / "timestamps.txt"
        if ts.is_file():
            for ln in ts.read_text().splitlines():
                parts = ln.split()
                if len(parts) == 2 and not ln.startswith("#"):
                    self.t_ns[parts[0]] = int(parts[1])
        self.stats = {"frames": 0, "unreadable": 0}
        if calibration is None and (self.folder / CAMERA_INFO).is_file():
            calibration = load_calibration(self.folder / CAMERA_INFO)
        self.undistort = None if calibration is None else Undistorter(calibration)
        if calibration is not None:
            self.stats["calibration"] = calibration.to_dict()

    @property
    def intrinsics(self):
        return None if self.undistort is None else self.undistort.K.copy()

    def __iter__(self):
        for i, p in enumerate(self.files):
            img = imread_rgb(p)
            if img is None:
                self.stats["unreadable"] += 1
                log.warning("unreadable image %s skipped", p)
                continue
            if self.undistort is not None:
                img = self.undistort(img)
            self.stats["frames"] += 1
            yield Frame(img, self.t_ns.get(p.name, int(round(i * 1e9 / self.fps))), i)


class OpenCVSource(FrameSource):
    """cv2.VideoCapture over a file, a webcam index or a stream URL.

    Live sources reconnect with exponential backoff when the stream drops;
    frames whose timestamp does not advance are counted as duplicates and
    dropped, gaps larger than 1.5 frame periods are counted as drops.
    """

    def __init__(self, target: str | int, live: bool | None = None, max_reconnects: int = 5, backoff_s: float = 0.5):
        self.target = target
        self.live = live if live is not None else not (isinstance(target, str) and Path(target).is_file())
        self.max_reconnects = max_reconnects
        self.backoff_s = backoff_s
        self.cap = None
        self.stats = {"frames": 0, "duplicates": 0, "dropped": 0, "reconnects": 0}

    def open(self):
        if isinstance(self.target, str) and not self.live and not Path(self.target).exists():
            raise SourceError(f"video file {self.target!r} does not exist")
        self.cap = cv2.VideoCapture(self.target)
        if not self.cap.isOpened():
            raise SourceError(f"cannot open {self.target!r} with OpenCV (codec, device index or URL wrong?)")
        self.fps = self.cap.get(cv2.CAP_PROP_FPS) or 30.0
        return self

    def close(self):
        if self.cap is not None:
            self.cap.release()
            self.cap = None

    def __iter__(self):
        if self.cap is None:
            self.open()
        index, last_ns, t0 = 0, None, time.monotonic_ns()
        period = 1e9 / self.fps if self.fps > 0 else None
        failures = 0
        while True:
            ok, img = self.cap.read()
            if not ok:
                if not self.live:
                    return
                failures += 1
                if failures > self.max_reconnects:
                    raise SourceError(f"{self.target!r}: stream lost after {self.max_reconnects} reconnects")
                time.sleep(self.backoff_s * 2 ** (failures - 1))
                self.cap.release()
                self.cap = cv2.VideoCapture(self.target)
                self.stats["reconnects"] += 1
                continue
            failures = 0
            if self.live:
                t_ns = time.monotonic_ns() - t0
            else:
                msec = self.cap.get(cv2.CAP_PROP_POS_MSEC)
                t_ns = int(round(msec * 1e6)) if msec > 0 or index == 0 else int(round(index * (period or 0)))
            if last_ns is not None:
                if t_ns <= last_ns:
                    self.stats["duplicates"] += 1
                    index += 1
                    continue
                if period and t_ns - last_ns > 1.5 * period:
                    self.stats["dropped"] += int(round((t_ns - last_ns) / period)) - 1
            last_ns = t_ns
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
            else:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            self.stats["frames"] += 1
            yield Frame(img, t_ns, index)
            index += 1


def open_source(
    spec: str, layout: str | None = None, topic: str | None = None, calibration: str | Calibration | None = None
) -> FrameSource:
    """``file.mp4`` | ``dir/`` | ``webcam:N`` | ``rtsp://...`` | ``http(s)://...`` |
    ``oak[:ID]`` | a ROS bag / MCAP file | ``sim[:SCENE[:TRAJ]][?frames=N,seed=S,fps=F]``.

    A folder in a dataset layout (7-Scenes, TartanAir, EuRoC, KITTI, TUM RGB-D;
    ``datasets.LAYOUTS``), optionally ``DIR@A:B[:S]``, streams its colour frames
    with their timestamps and ground truth; ``layout="folder"`` reads any
    folder as plain images, ``layout=NAME`` forces a layout. ``calibration``:
    the camera's (a ``Calibration`` or a file for ``load_calibration``): the
    frames come undistorted and the source knows its ``focal_px``; for a bag
    it replaces the CameraInfo, for an OAK the factory calibration; the
    dataset layouts and the simulator carry their own and refuse one."""
    if isinstance(calibration, (str, Path)):
        calibration = load_calibration(calibration)
    src = _open(spec, layout, topic, calibration)
    if calibration is not None and not isinstance(src, _takes_calibration()):
        src = Calibrated(src, calibration)  # refuses a source with its own intrinsics
    return src


def _takes_calibration() -> tuple[type, ...]:
    from .bag import BagSource
    from .oak import OakSource

    return BagSource, OakSource, FolderSource


def _open(spec: str, layout: str | None, topic: str | None, calibration: Calibration | None) -> FrameSource:
    if spec.startswith("webcam:"):
        try:
            return OpenCVSource(int(spec.split(":", 1)[1]), live=True)
        except ValueError:
            raise SourceError(f"{spec=}: expected webcam:N with an integer N") from None
    if re.match(r"^(rtsp|rtmp|http|https)://", spec):
        return OpenCVSource(spec, live=True)
    if spec == "sim" or spec.startswith("sim:"):
        from abot_sim import parse_sim_spec

        try:
            return parse_sim_spec(spec)
        except ValueError as e:
            raise SourceError(f"{spec=}: {e}") from None
    if spec == "oak" or spec.startswith("oak:"):
        from .oak import OakSource

        return OakSource(device_id=spec.split(":", 1)[1] or None if ":" in spec else None, calibration=calibration)
    from .bag import BagSource, is_bag
    from .datasets import detect_layout, open_layout, parse_range

    if is_bag(Path(spec)):
        return BagSource(spec, topic, calibration=calibration)
    if topic is not None:
        raise SourceError(f"--topic {topic!r} is for ROS bags and MCAP files; {spec!r} is not one")

    root = parse_range(spec)[0]
    if layout not in (None, "folder") or (layout is None and Path(root).is_dir() and detect_layout(Path(root))):
        return open_layout(spec, layout)
    p = Path(spec)
    if p.is_dir():
        return FolderSource(p, calibration=calibration)
    if p.is_file():
        return OpenCVSource(str(p), live=False)
    raise SourceError(f"source {spec!r}: no such file or folder (or use webcam:N / rtsp://...)")
