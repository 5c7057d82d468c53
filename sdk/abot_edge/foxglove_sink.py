"""Foxglove outputs of a run (optional extra ``foxglove``: pip install
'abot-edge[foxglove]'): an MCAP file and/or a live WebSocket server with the
same channels, in Foxglove's own schemas.

Channels (frame ids: ``world``, ``camera``; OpenCV camera axes):

- ``/abot/pose``   ``foxglove.PoseInFrame``: the camera pose in ``world``
- ``/tf``          ``foxglove.FrameTransform``: ``world`` -> ``camera``
- ``/abot/image``  ``foxglove.CompressedImage`` (JPEG): the model input
- ``/abot/points`` ``foxglove.PointCloud``: the frame's confident points in
  ``world`` (x, y, z float32 + confidence), at the dense rate

Every message's log time is the frame's capture time. The MCAP writer is
flushed after every frame (``flush_every``), so a killed run leaves a file
whose completed frames a streaming reader recovers. The server's per-client
queue is bounded (the SDK drops the oldest message for a slow client): a
viewer that connects late, lags or drops never stalls the stream.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from .errors import InputError
from .se3 import rot_to_quat_xyzw

TOPICS = ("/abot/pose", "/tf", "/abot/image", "/abot/points")


def _foxglove():
    try:
        import foxglove
    except ImportError:
        raise InputError("--mcap / --live need foxglove-sdk: pip install 'abot-edge[foxglove]'") from None
    return foxglove


def parse_host_port(spec: str | None, default_port: int = 8765) -> tuple[str, int]:
    """``PORT`` | ``HOST:PORT`` | ``HOST`` | None -> (host, port); localhost unless told."""
    if not spec:
        return "127.0.0.1", default_port
    if spec.isdigit():
        host, port = "", spec
    elif ":" in spec:
        host, _, port = spec.rpartition(":")
    else:
        host, port = spec, ""
    try:
        p = int(port) if port else default_port
    except ValueError:
        raise InputError(f"--live {spec!r}: expected PORT, HOST or HOST:PORT") from None
    if not 0 <= p < 65536:
        raise InputError(f"--live {spec!r}: port {p} out of range")
    return host or "127.0.0.1", p


class FoxgloveSink:
    """``log(res)`` per ``FrameResult``; ``close()`` finishes the MCAP and stops the server."""

    def __init__(
        self,
        mcap_path=None,
        live: str | None = None,
        max_points: int = 20000,
        conf_threshold: float = 0.2,
        jpeg_quality: int = 80,
        flush_every: int = 1,
        backlog: int = 256,
    ):
        if mcap_path is None and live is None:
            raise InputError("FoxgloveSink needs an MCAP path, a live address, or both")
        fg = _foxglove()
        from foxglove import channels as ch
        from foxglove import messages as msg

        self.fg, self.msg = fg, msg
        self.ctx = fg.Context()
        self.pose = ch.PoseInFrameChannel("/abot/pose", context=self.ctx)
        self.tf = ch.FrameTransformChannel("/tf", context=self.ctx)
        self.image = ch.CompressedImageChannel("/abot/image", context=self.ctx)
        self.points = ch.PointCloudChannel("/abot/points", context=self.ctx)
        self.writer = None
        if mcap_path is not None:
            self.writer = fg.open_mcap(str(mcap_path), allow_overwrite=True, context=self.ctx)
        self.server = None
        if live is not None:
            host, port = parse_host_port(live)
            self.server = fg.start_server(
                name="abot-edge", host=host, port=port, context=self.ctx, message_backlog_size=backlog
            )
        self.max_points, self.conf_threshold = max_points, conf_threshold
        self.jpeg_quality, self.flush_every = jpeg_quality, max(1, flush_every)
        self._rng = np.random.default_rng(0)
        self.stats = {"frames": 0, "point_clouds": 0, "images": 0}

    @property
    def port(self) -> int | None:
        return self.server.port if self.server is not None else None

    def _stamp(self, t_s: float):
        sec = int(np.floor(t_s))
        return self.msg.Timestamp(sec, int(round((t_s - sec) * 1e9)) % 1_000_000_000)

    def log(self, res) -> None:
        m = self.msg
        t_s = float(res.timestamp) if res.timestamp is not None else time.time()
        log_time = int(round(t_s * 1e9))
        ts = self._stamp(t_s)
        T = res.T_world_cam
        q = rot_to_quat_xyzw(T[:3, :3])
        pos = m.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        rot = m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
        self.pose.log(
            m.PoseInFrame(timestamp=ts, frame_id="world", pose=m.Pose(position=pos, orientation=rot)),
            log_time=log_time,
        )
        self.tf.log(
            m.FrameTransform(
                timestamp=ts, parent_frame_id="world", child_frame_id="camera", translation=pos, rotation=rot
            ),
            log_time=log_time,
        )
        if res.image is not None:
            u8 = (np.clip(res.image, 0, 1) * 255 + 0.5).astype(np.uint8)
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
            )
            if ok:
                self.image.log(
                    m.CompressedImage(timestamp=ts, frame_id="camera", data=buf.tobytes(), format="jpeg"),
                    log_time=log_time,
                )
                self.stats["images"] += 1
        if res.points_world is not None and res.conf is not None:
            pts = res.points_world.reshape(-1, 3)
            conf = res.conf.reshape(-1)
            keep = np.flatnonzero((conf >= self.conf_threshold) & np.isfinite(pts).all(1))
            if len(keep) > self.max_points:
                keep = self._rng.choice(keep, self.max_points, replace=False)
            if len(keep):
                data = np.concatenate([pts[keep], conf[keep, None]], 1).astype("<f4")  # [N, 4]
                F = m.PackedElementFieldNumericType.Float32
                fields = [m.PackedElementField(name=n, offset=4 * k, type=F) for k, n in enumerate("xyz")]
                fields.append(m.PackedElementField(name="confidence", offset=12, type=F))
                self.points.log(
                    m.PointCloud(timestamp=ts, frame_id="world", point_stride=16, fields=fields, data=data.tobytes()),
                    log_time=log_time,
                )
                self.stats["point_clouds"] += 1
        self.stats["frames"] += 1
        if self.writer is not None and self.stats["frames"] % self.flush_every == 0:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None
