"""ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage, a directory or a bare
``.db3`` / ``.mcap`` file) as frame sources, with the ``rosbags`` library
(the ``bags`` extra; pure Python).

``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16, 8UC1/3,
16UC1, bayer_*8) and ``sensor_msgs/CompressedImage`` (JPEG, PNG) are read;
header stamps are the timestamps (the bag's receive time where a header is
zero). A ``sensor_msgs/CameraInfo`` beside the image topic (or a
calibration file, which takes its place) gives the intrinsics (in
``stats["camera_info"]``) and ``focal_px``; where it has distortion, the
frames are undistorted to a pinhole with square pixels
(``calibration.Undistorter``) at the CameraInfo's resolution. A message that does
not decode is a counted skip; a bag that dies mid-way is a ``SourceError``
after every frame before it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from abot_edge.errors import SourceError
from abot_edge.source import Frame, FrameSource

from .calibration import Calibration, Undistorter

log = logging.getLogger(__name__)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
# ROS Bayer names -> OpenCV conversion codes (OpenCV names the pattern by its second row)
BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}


def is_bag(path: Path) -> bool:
    """A ROS 1 bag, an MCAP / sqlite3 file, or a ROS 2 bag directory."""
    path = Path(path)
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / "metadata.yaml").is_file())


def _reader(path: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SourceError(
            f"{str(path)!r} is a ROS bag / MCAP file: reading it needs the rosbags library "
            "(pip install 'abot-edge[bags]')"
        ) from None
    # bags without embedded definitions (older ROS 2 sqlite3 bags) decode with Humble's types
    return AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def list_topics(path) -> list[dict]:
    """Every topic of a bag: name, message type, message count."""
    reader = _reader(Path(path))
    try:
        with reader:
            return [
                {"topic": c.topic, "msgtype": c.msgtype, "messages": c.msgcount}
                for c in sorted(reader.connections, key=lambda c: c.topic)
            ]
    except Exception as e:  # rosbags raises its own families for damaged files
        raise SourceError(f"{str(path)!r}: not a readable bag ({type(e).__name__}: {e})") from None


def image_from_msg(msg, msgtype: str) -> np.ndarray:
    """A ``sensor_msgs`` Image or CompressedImage -> RGB uint8 ``[H, W, 3]``
    (raises ``ValueError`` for an encoding it does not know)."""
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype.endswith("CompressedImage"):
        if "compressedDepth" in msg.format:
            raise ValueError(f"format {msg.format!r} is a depth image, not a camera frame")
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"CompressedImage of format {msg.format!r} does not decode")
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        if img.ndim == 2:
            return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    enc, h, w, step = msg.encoding.lower(), int(msg.height), int(msg.width), int(msg.step)
    if h * step > data.size or h == 0 or w == 0:
        raise ValueError(f"Image {w}x{h} with step {step} needs {h * step} bytes, has {data.size}")
    rows = data[: h * step].reshape(h, step)
    if enc in ("mono16", "16uc1"):
        a = rows[:, : 2 * w].copy().view(">u2" if msg.is_bigendian else "<u2").reshape(h, w)
        return cv2.cvtColor((a >> 8).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    ch = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1}.get(enc)
    if ch is None and enc in BAYER:
        ch = 1
    if ch is None:
        raise ValueError(
            f"image encoding {msg.encoding!r} not supported (rgb8, bgr8, rgba8, bgra8, mono8, mono16, bayer_*8)"
        )
    a = np.ascontiguousarray(rows[:, : w * ch]).reshape(h, w, ch)
    if enc in BAYER:
        return cv2.cvtColor(a[..., 0], BAYER[enc])
    if ch == 1:
        return cv2.cvtColor(a[..., 0], cv2.COLOR_GRAY2RGB)
    if enc in ("bgr8", "8uc3"):
        return cv2.cvtColor(a, cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return np.ascontiguousarray(a[..., :3])
    if enc == "bgra8":
        return cv2.cvtColor(a, cv2.COLOR_BGRA2RGB)
    return a


def _stamp_ns(msg, fallback: int) -> int:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec) if st is not None else 0
    return ns if ns > 0 else int(fallback)


class BagSource(FrameSource):
    """Frames of one image topic of a bag; ``topic=None`` takes the only one.
    ``calibration``: the camera's, in place of the bag's CameraInfo;
    ``undistort=False`` streams the frames as recorded (``focal_px`` is then
    the raw camera's)."""

    def __init__(self, path, topic: str | None = None, undistort: bool = True, calibration: Calibration | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise SourceError(f"bag {str(self.path)!r} does not exist")
        topics = list_topics(self.path)
        images = [t for t in topics if t["msgtype"] in IMAGE_TYPES]
        if topic is None:
            if not images:
                raise SourceError(
                    f"{str(self.path)!r} has no sensor_msgs Image or CompressedImage topic "
                    f"(topics: {', '.join(t['topic'] for t in topics) or 'none'})"
                )
            if len(images) > 1:
                raise SourceError(
                    f"{str(self.path)!r} has several image topics ({', '.join(t['topic'] for t in images)}): "
                    "pick one with --topic"
                )
            topic = images[0]["topic"]
        chosen = [t for t in images if t["topic"] == topic]
        if not chosen:
            raise SourceError(
                f"{str(self.path)!r}: no image topic {topic!r}; image topics: "
                f"{', '.join(t['topic'] for t in images) or 'none'} (--list-topics lists all)"
            )
        self.topic, self.msgtype = topic, chosen[0]["msgtype"]
        self.n_messages = chosen[0]["messages"]
        self.undistort = undistort
        self.camera_info = self._camera_info(topics)
        self.calibration = calibration or self._calibration(self.camera_info)
        self._undistorter = None
        if self.calibration is not None and self.undistort:
            self._undistorter = Undistorter(self.calibration, self.calibration.size or self._first_size())
        self.stats = {
            "frames": 0,
            "bad_messages": 0,
            "topic": topic,
            "msgtype": self.msgtype,
            "camera_info": self.camera_info,
        }
        if calibration is not None:
            self.stats["calibration"] = calibration.to_dict()
        if self._undistorter is not None and self.calibration.distorted:
            self.stats["undistorted_K"] = self._undistorter.K.tolist()

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the frames as they come out (None: no CameraInfo, no calibration)."""
        if self._undistorter is not None:
            return self._undistorter.K.copy()
        if self.calibration is None:
            return None
        return self.calibration.at(*self._first_size())

    def _calibration(self, ci: dict | None) -> Calibration | None:
        if ci is None:
            return None
        size = (ci["width"], ci["height"]) if ci["width"] > 1 and ci["height"] > 1 else None
        try:
            fisheye = ci["distortion_model"] in ("equidistant", "fisheye")
            return Calibration(ci["K"], ci["D"], size, fisheye, f"CameraInfo {ci['topic']}")
        except SourceError as e:  # a CameraInfo left unfilled (K all zero): the frames are still good
            log.warning("%s: %s; ignored", self.path, e)
            return None

    def _first_size(self) -> tuple[int, int]:
        """(w, h) of the topic's first frame that decodes (read once)."""
        if getattr(self, "_size", None) is None:
            for img, _, _ in self._images():
                self._size = img.shape[1], img.shape[0]
                break
            else:
                raise SourceError(f"{str(self.path)!r}: no frame of {self.topic} decodes")
        return self._size

    def _images(self, stats: dict | None = None):
        """(RGB frame, t_ns, message index) of the topic's messages; one that
        does not decode is counted in ``stats`` and skipped."""
        reader = _reader(self.path)
        index = 0
        with reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for conn, t_bag, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    img = image_from_msg(msg, conn.msgtype)
                except Exception as e:  # one bad message: counted, the stream goes on
                    if stats is not None:
                        stats["bad_messages"] += 1
                        log.warning("%s message %d skipped: %s", self.topic, index, e)
                    index += 1
                    continue
                yield img, _stamp_ns(msg, t_bag), index
                index += 1

    def _camera_info(self, topics: list[dict]) -> dict | None:
        """The first CameraInfo of the topic's namespace (``/cam/image_raw`` -> ``/cam/camera_info``)."""
        ns = self.topic.rsplit("/", 2 if self.topic.endswith("/compressed") else 1)[0]
        infos = [t["topic"] for t in topics if t["msgtype"] == INFO_TYPE]
        near = [t for t in infos if t.rsplit("/", 1)[0] == ns] or (infos if len(infos) == 1 else [])
        if not near:
            return None
        reader = _reader(self.path)
        with reader:
            conns = [c for c in reader.connections if c.topic == near[0]]
            for conn, _, raw in reader.messages(connections=conns):
                m = reader.deserialize(raw, conn.msgtype)
                K = np.asarray(getattr(m, "k", getattr(m, "K", None)), np.float64).reshape(3, 3)
                D = np.asarray(getattr(m, "d", getattr(m, "D", [])), np.float64)
                return {
                    "topic": near[0],
                    "width": int(m.width),
                    "height": int(m.height),
                    "K": K.tolist(),
                    "D": D.tolist(),
                    "distortion_model": str(m.distortion_model),
                }
        return None

    def __iter__(self):
        try:
            for img, t_ns, index in self._images(self.stats):
                if self._undistorter is not None:
                    img = self._undistorter(img)
                self.stats["frames"] += 1
                yield Frame(img, t_ns, index)
        except SourceError:
            raise
        except Exception as e:  # a truncated or damaged bag: what came before is kept by the caller
            n = self.stats["frames"] + self.stats["bad_messages"]
            raise SourceError(
                f"{str(self.path)!r} died after {n} messages of {self.topic} ({type(e).__name__}: {e})"
            ) from None
