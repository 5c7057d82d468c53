"""Serial odometry link: a versioned binary frame for robots (and its decoder,
the robot-side reference), MAVLink ODOMETRY for autopilots, and a sink that
never blocks the pipeline (bounded queue, drop-oldest, counted) and survives
the port going away and coming back.

abot frame, version 1, little-endian, 60 bytes::

    off size field
      0   2  sync        0xAB 0x0E
      2   1  version     1
      3   1  flags       bit0 pose valid, bit1 stream reset (first frame),
                         bit2 frames were dropped before this one
      4   4  sequence    uint32, +1 per frame sent (wraps)
      8   8  t_ns        int64, capture time in ns
     16  24  position    3 x float64, metres, world frame (first camera, OpenCV axes)
     40  16  quaternion  4 x float32, qx qy qz qw, rotation world <- camera
     56   2  quality     uint16, 0..65535 (mean map confidence; 0 = unknown)
     58   2  crc16       CRC-16/CCITT-FALSE over bytes 2..57
"""

from __future__ import annotations

import binascii
import collections
import logging
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
from abot_edge.se3 import rot_to_quat_xyzw

log = logging.getLogger(__name__)

SYNC = b"\xab\x0e"
VERSION = 1
_BODY = struct.Struct("<BBIq3d4fH")  # version .. quality
FRAME_SIZE = 2 + _BODY.size + 2
FLAG_VALID, FLAG_RESET, FLAG_DROPPED = 1, 2, 4


def crc16(data: bytes) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class OdomFrame:
    sequence: int
    t_ns: int
    position: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    flags: int = FLAG_VALID
    quality: int = 0


def encode(f: OdomFrame) -> bytes:
    body = _BODY.pack(VERSION, f.flags, f.sequence & 0xFFFFFFFF, f.t_ns, *f.position, *f.quat_xyzw, f.quality)
    return SYNC + body + struct.pack("<H", crc16(body))


class Decoder:
    """Incremental decoder: feed bytes, get frames; resynchronises on the
    sync word after noise and rejects frames whose CRC does not match."""

    def __init__(self):
        self.buf = bytearray()
        self.stats = {"frames": 0, "crc_errors": 0, "bad_version": 0, "skipped_bytes": 0}

    def feed(self, data: bytes) -> list[OdomFrame]:
        self.buf += data
        out = []
        while True:
            i = self.buf.find(SYNC)
            if i < 0:
                keep = 1 if self.buf.endswith(SYNC[:1]) else 0
                self.stats["skipped_bytes"] += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                return out
            if i:
                self.stats["skipped_bytes"] += i
                del self.buf[:i]
            if len(self.buf) < FRAME_SIZE:
                return out
            body = bytes(self.buf[2 : 2 + _BODY.size])
            (crc,) = struct.unpack_from("<H", self.buf, 2 + _BODY.size)
            if crc != crc16(body):
                self.stats["crc_errors"] += 1
                del self.buf[:1]  # not a frame start after all: search again from the next byte
                continue
            v, flags, seq, t_ns, x, y, z, qx, qy, qz, qw, quality = _BODY.unpack(body)
            if v != VERSION:
                self.stats["bad_version"] += 1
                del self.buf[:FRAME_SIZE]
                continue
            del self.buf[:FRAME_SIZE]
            self.stats["frames"] += 1
            out.append(OdomFrame(seq, t_ns, (x, y, z), (qx, qy, qz, qw), flags, quality))


# OpenCV camera axes -> FRD (forward, right, down): forward = z, right = x, down = y
_CAM_TO_FRD = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)


def mavlink_odometry(T_world_cam: np.ndarray, t_ns: int, reset_counter: int = 0, quality: int = -1) -> bytes:
    """MAVLink v2 ODOMETRY (id 331) bytes: pose of the camera body (FRD) in
    MAV_FRAME_LOCAL_FRD anchored at the first camera."""
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    P = _CAM_TO_FRD
    R = P @ T_world_cam[:3, :3] @ P.T
    p = P @ T_world_cam[:3, 3]
    qx, qy, qz, qw = rot_to_quat_xyzw(R)
    nan21 = [float("nan")] * 21
    msg = mav.odometry_encode(
        int(t_ns // 1000),
        mavlink2.MAV_FRAME_LOCAL_FRD,
        mavlink2.MAV_FRAME_BODY_FRD,
        *map(float, p),
        [float(qw), float(qx), float(qy), float(qz)],
        float("nan"),
        float("nan"),
        float("nan"),
        float("nan"),
        float("nan"),
        float("nan"),
        nan21,
        nan21,
        reset_counter & 0xFF,
        mavlink2.MAV_ESTIMATOR_TYPE_VIO,
        quality,
    )
    return msg.pack(mav)


FORMATS = ("abot", "mavlink")


class SerialOdometrySink:
    """Streams ``FrameResult`` poses to a serial port (or any pyserial URL,
    e.g. ``loop://``) from a background thread.

    ``put`` never blocks: the queue holds ``queue_size`` frames and drops the
    oldest when full (``stats["dropped"]``). If the port fails, the writer
    reopens it with backoff (``stats["reconnects"]``) while frames keep
    queueing (and dropping) in the meantime.
    """

    def __init__(
        self, port: str, baud: int = 115200, fmt: str = "abot", queue_size: int = 32, reconnect_s: float = 0.2
    ):
        if fmt not in FORMATS:
            raise ValueError(f"unknown serial format {fmt=}; one of {FORMATS}")
        try:
            import serial  # noqa: F401
        except ImportError:
            raise ImportError("the serial sink needs pyserial: pip install 'abot-edge[devices]'") from None
        self.port, self.baud, self.fmt, self.reconnect_s = port, baud, fmt, reconnect_s
        self.q: collections.deque = collections.deque(maxlen=queue_size)
        self.cv = threading.Condition()
        self.stats = {"queued": 0, "sent": 0, "dropped": 0, "reconnects": 0, "write_errors": 0}
        self.seq = 0
        self._dropped_since_sent = False
        self._stop = False
        self.ser = None
        self._open()
        self.thread = threading.Thread(target=self._run, name="abot-serial", daemon=True)
        self.thread.start()

    def _open(self) -> bool:
        import serial

        try:
            self.ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0.5, write_timeout=0.5)
            return True
        except (serial.SerialException, OSError) as e:
            log.warning("serial %s: %s", self.port, e)
            self.ser = None
            return False

    def put(self, result, quality: float | None = None) -> None:
        """Queue one frame's pose (``FrameResult``); never blocks."""
        t_ns = int(round((result.timestamp or 0.0) * 1e9))
        q16 = 0 if quality is None else int(np.clip(quality, 0, 1) * 65535)
        with self.cv:
            if len(self.q) == self.q.maxlen:
                self.stats["dropped"] += 1
                self._dropped_since_sent = True
            self.q.append((result.index, t_ns, np.asarray(result.T_world_cam, float).copy(), q16))
            self.stats["queued"] += 1
            self.cv.notify()

    def _payload(self, index, t_ns, T, q16, dropped) -> bytes:
        if self.fmt == "mavlink":
            return mavlink_odometry(T, t_ns, quality=min(100, q16 * 100 // 65535) if q16 else -1)
        flags = FLAG_VALID | (FLAG_RESET if index == 0 else 0) | (FLAG_DROPPED if dropped else 0)
        f = OdomFrame(self.seq, t_ns, tuple(T[:3, 3]), tuple(rot_to_quat_xyzw(T[:3, :3])), flags, q16)
        return encode(f)

    def _run(self) -> None:
        import termios

        import serial

        while True:
            with self.cv:
                while not self.q and not self._stop:
                    self.cv.wait(0.1)
                if self._stop and not self.q:
                    return
                item = self.q.popleft()
                dropped, self._dropped_since_sent = self._dropped_since_sent, False
            data = self._payload(*item, dropped)
            while True:
                if self.ser is None:
                    time.sleep(self.reconnect_s)
                    if self._stop:
                        return
                    if self._open():
                        self.stats["reconnects"] += 1
                    continue
                try:
                    self.ser.write(data)
                    self.ser.flush()
                    self.stats["sent"] += 1
                    self.seq += 1
                    break
                except (serial.SerialException, OSError, termios.error) as e:
                    # a vanished tty fails tcdrain with termios.error, which is not an OSError
                    log.warning("serial write failed (%s); reconnecting", e)
                    self.stats["write_errors"] += 1
                    try:
                        self.ser.close()
                    except Exception:  # noqa: BLE001 - the port is already gone
                        log.debug("close after failure also failed", exc_info=True)
                    self.ser = None

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued (up to ``timeout``), then close the port."""
        deadline = time.monotonic() + timeout
        while self.q and time.monotonic() < deadline and self.ser is not None:
            time.sleep(0.01)
        self._stop = True
        with self.cv:
            self.cv.notify()
        self.thread.join(timeout=max(0.1, deadline - time.monotonic()))
        if self.ser is not None:
            self.ser.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def listen(port: str, baud: int = 115200, max_frames: int | None = None, timeout_s: float | None = None):
    """Robot-side reference: yield decoded abot frames from a port."""
    import serial

    ser = serial.serial_for_url(port, baudrate=baud, timeout=0.2)
    dec = Decoder()
    n, t0 = 0, time.monotonic()
    try:
        while max_frames is None or n < max_frames:
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                return
            for f in dec.feed(ser.read(max(1, ser.in_waiting or 1))):
                n += 1
                yield f
                if max_frames is not None and n >= max_frames:
                    return
    finally:
        ser.close()
