"""OAK cameras through DepthAI v3: RGB at a chosen size/FPS with device
timestamps, read from a non-blocking bounded queue (the oldest frame is
dropped when the consumer falls behind; drops counted from sequence gaps).

The camera's factory calibration (read from the device when it opens,
scaled and cropped to the requested size by DepthAI) gives ``focal_px`` and
undistorts the frames to a pinhole (``calibration.Undistorter``); a
``Calibration`` passed in takes its place.

Without hardware the same queue and conversion code runs on a host-only
pipeline (``dai.Pipeline(False)``) fed by ``FrameFeeder``, a ThreadedHostNode
that sends recorded frames as ImgFrames (used by the tests and for replay).
"""

from __future__ import annotations

import datetime
import logging
import time

import cv2
import numpy as np
from abot_edge.errors import SourceError
from abot_edge.source import Frame, FrameSource

from .calibration import Calibration, Undistorter

log = logging.getLogger(__name__)


def _dai():
    try:
        import depthai as dai
    except ImportError:
        raise SourceError("OAK cameras need depthai v3: pip install 'abot-edge[devices]'") from None
    return dai


def make_feeder_class():
    dai = _dai()

    class FrameFeeder(dai.node.ThreadedHostNode):
        """Sends ``frames`` ((RGB uint8 image, t_ns) pairs) as BGR888i ImgFrames."""

        def __init__(self):
            super().__init__()
            self.out = self.createOutput()
            self.frames: list = []
            self.period_s = 0.0

        def run(self):
            for seq, (img, t_ns) in enumerate(self.frames):
                if not self.isRunning():
                    return
                f = dai.ImgFrame()
                f.setCvFrame(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), dai.ImgFrame.Type.BGR888i)
                f.setTimestampDevice(datetime.timedelta(microseconds=t_ns / 1000))
                f.setTimestamp(datetime.timedelta(microseconds=t_ns / 1000))
                f.setSequenceNum(seq)
                self.out.send(f)
                if self.period_s:
                    time.sleep(self.period_s)
            while self.isRunning():  # stay alive until the pipeline stops (a clean shutdown)
                time.sleep(0.01)

    return FrameFeeder


def calibration_from_dai(handler, width: int, height: int, socket=None) -> Calibration:
    """A DepthAI ``CalibrationHandler``'s camera (``CAM_A`` unless ``socket``)
    at the ``width x height`` output the Camera node gives (scaled to cover,
    then cropped, as ``requestOutput`` does)."""
    dai = _dai()
    socket = dai.CameraBoardSocket.CAM_A if socket is None else socket
    K = np.array(handler.getCameraIntrinsics(socket, width, height, keepAspectRatio=True), np.float64)
    D = np.array(handler.getDistortionCoefficients(socket), np.float64)
    fisheye = handler.getDistortionModel(socket) == dai.CameraModel.Fisheye
    return Calibration(K, D[:4] if fisheye else D, (width, height), fisheye, f"OAK calibration {socket}")


class OakSource(FrameSource):
    """``with OakSource(width=640, height=400, fps=30) as cam: for f in cam: ...``

    ``device_id``: MXID or IP of a specific device (None: the first found).
    ``feed``: list of (RGB image, t_ns) to replay through a host-only
    pipeline instead of a camera (no hardware needed). ``calibration``: the
    camera's, in place of the device's own (a replay has none unless given);
    ``undistort=False`` streams the frames as the camera gives them.
    """

    def __init__(
        self,
        device_id: str | None = None,
        width: int = 640,
        height: int = 400,
        fps: float = 30.0,
        queue_size: int = 4,
        stall_timeout_s: float = 5.0,
        feed: list | None = None,
        feed_period_s: float = 0.0,
        calibration: Calibration | None = None,
        undistort: bool = True,
    ):
        self.device_id, self.size, self.fps = device_id, (width, height), fps
        self.queue_size, self.stall_timeout_s = queue_size, stall_timeout_s
        self.feed, self.feed_period_s = feed, feed_period_s
        self.live = feed is None  # a camera: run steps frame by frame (no lookahead)
        self.pipeline = self.queue = None
        self.calibration, self.undistort = calibration, undistort
        self._undistorter = None
        self.stats = {"frames": 0, "dropped": 0}
        if calibration is not None:
            self._calibrate(calibration)

    def _calibrate(self, calib: Calibration) -> None:
        self.calibration = calib
        self.stats["calibration"] = calib.to_dict()
        if self.undistort:
            self._undistorter = Undistorter(calib)

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the frames as they come out (a camera: known once it is open)."""
        if self._undistorter is not None:
            return self._undistorter.K.copy()
        return None if self.calibration is None else self.calibration.K.copy()

    def open(self) -> OakSource:
        dai = _dai()
        if self.feed is not None:
            self.pipeline = dai.Pipeline(False)
            feeder = self.pipeline.create(make_feeder_class())
            feeder.frames, feeder.period_s = self.feed, self.feed_period_s
            out = feeder.out
        else:
            try:
                if self.device_id:
                    device = dai.Device(dai.DeviceInfo(self.device_id))
                    self.pipeline = dai.Pipeline(device)
                else:
                    self.pipeline = dai.Pipeline()
            except RuntimeError as e:
                raise SourceError(
                    f"no OAK device {'(' + self.device_id + ') ' if self.device_id else ''}found ({e}); plug one in "
                    "(USB3 cable, udev rules for 03e7), or use webcam:N / a file / sim"
                ) from None
            if self.calibration is None:
                try:
                    handler = self.pipeline.getDefaultDevice().readCalibration()
                    self._calibrate(calibration_from_dai(handler, *self.size))
                except (RuntimeError, SourceError) as e:  # an uncalibrated board still streams
                    log.warning("OAK: no usable factory calibration (%s); the frames stay as they come", e)
            cam = self.pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
            out = cam.requestOutput(self.size, dai.ImgFrame.Type.BGR888i, fps=self.fps)
        self.queue = out.createOutputQueue(maxSize=self.queue_size, blocking=False)
        self.pipeline.start()
        return self

    def close(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline.wait()
            self.pipeline = None

    def __iter__(self):
        if self.pipeline is None:
            self.open()
        last_seq, n_feed = None, len(self.feed) if self.feed is not None else None
        t_last = time.monotonic()
        while True:
            msg = self.queue.tryGet()
            if msg is None:
                if n_feed is not None and last_seq == n_feed - 1:
                    return  # the replay is over
                if time.monotonic() - t_last > self.stall_timeout_s:
                    if n_feed is not None:
                        return
                    raise SourceError(f"OAK: no frame for {self.stall_timeout_s} s (cable or power?)")
                time.sleep(0.002)
                continue
            t_last = time.monotonic()
            seq = msg.getSequenceNum()
            if last_seq is not None and seq > last_seq + 1:
                self.stats["dropped"] += seq - last_seq - 1
            elif last_seq is None and n_feed is not None and seq > 0:
                self.stats["dropped"] += seq
            last_seq = seq
            img = cv2.cvtColor(msg.getCvFrame(), cv2.COLOR_BGR2RGB)
            if self._undistorter is not None:
                img = self._undistorter(img)
            t_ns = int(msg.getTimestampDevice() / datetime.timedelta(microseconds=1)) * 1000
            self.stats["frames"] += 1
            yield Frame(np.ascontiguousarray(img), t_ns, seq)
