"""Rerun recording of a run (optional extra ``viz``: pip install 'abot-edge[viz]').

Logs, per frame: the camera pose (``world/camera``), its pinhole and input
image, the local dense points with confidence colouring when computed, and
the trajectory so far as a line strip (kept as a bounded polyline)."""

from __future__ import annotations

import numpy as np


class RerunRecorder:
    def __init__(self, path: str, fov_deg: float = 70.0, max_points: int = 20000, app_id: str = "abot-edge"):
        try:
            import rerun as rr
        except ImportError:
            raise ImportError("--rerun needs rerun-sdk: pip install 'abot-edge[viz]'") from None
        self.rr = rr
        self.rec = rr.RecordingStream(app_id)
        self.rec.save(path)
        self.fov = np.radians(fov_deg)
        self.max_points = max_points
        self.track: list[np.ndarray] = []
        self._rng = np.random.default_rng(0)
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # OpenCV axes for the first camera

    def log(self, res) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(res.index))
        if res.timestamp is not None:
            rec.set_time("capture", duration=float(res.timestamp))
        T = res.T_world_cam
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.track.append(T[:3, 3].copy())
        if len(self.track) > 100_000:  # bounded: keep every other point of the old half
            self.track = self.track[: len(self.track) // 2 : 2] + self.track[len(self.track) // 2 :]
        rec.log("world/trajectory", rr.LineStrips3D([np.asarray(self.track)]))
        if res.image is not None:
            H, W = res.image.shape[:2]
            f = float(0.5 * W / np.tan(self.fov / 2))
            rec.log("world/camera/image", rr.Pinhole(focal_length=f, width=W, height=H))
            rec.log("world/camera/image", rr.Image((np.clip(res.image, 0, 1) * 255).astype(np.uint8)))
        if res.points_world is not None:
            pts = res.points_world.reshape(-1, 3)
            conf = res.conf.reshape(-1)
            if len(pts) > self.max_points:
                sel = self._rng.choice(len(pts), self.max_points, replace=False)
                pts, conf = pts[sel], conf[sel]
            col = np.stack([1 - conf, conf, 0.3 * np.ones_like(conf)], 1)
            rec.log("world/points", rr.Points3D(pts, colors=(col * 255).astype(np.uint8)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
