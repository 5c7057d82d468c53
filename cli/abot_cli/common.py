"""Helpers the commands share: progress, signals, the default package, JSON output."""

from __future__ import annotations

import argparse
import signal
import sys
import time

from abot_edge.errors import AbotEdgeError, InputError
from abot_edge.package import check_step_smooth


def _need_export():
    try:
        import abot_export  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        raise AbotEdgeError(
            f"this command needs the export extra ({e.name} missing): pip install 'abot-edge[export]'"
        ) from None


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Progress:
    """tqdm when installed, else a line to stderr every few seconds."""

    def __init__(self, total: int | None, desc: str):
        self.n, self.t0, self.last = 0, time.perf_counter(), 0.0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None
        self.desc = desc

    def update(self, **postfix) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)
        elif time.perf_counter() - self.last > 5:
            self.last = time.perf_counter()
            fps = self.n / (self.last - self.t0)
            print(f"{self.desc}: {self.n} frames, {fps:.1f} fps", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _sigterm_to_interrupt() -> None:
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def _track_option(flag: str, field: str, value: int) -> int:
    """A ``TrackConfig`` option as told, or a clear error naming ``flag``
    (before minutes of streaming)."""
    from abot_edge.tracks import TrackConfig

    try:
        TrackConfig(**{field: value})
    except ValueError as e:
        raise AbotEdgeError(f"{flag} {value}: {e}") from None
    return value


def check_track_scale(scale: int) -> int:
    """``--track-scale`` as told, or a clear error."""
    return _track_option("--track-scale", "max_scale", scale)


def check_track_window(frames: int) -> int:
    """``--track-window`` as told, or a clear error."""
    return _track_option("--track-window", "window_frames", frames)


def check_window_scale(tau_s: float, window: int | None = None) -> float:
    """``--window-scale`` as told (with ``--track-window``), or a clear error."""
    from abot_edge.tracks import WINDOW_FRAMES, TrackConfig

    try:
        TrackConfig(window_frames=WINDOW_FRAMES if window is None else window, window_scale_tau_s=tau_s)
    except ValueError as e:
        raise AbotEdgeError(f"--window-scale {tau_s}: {e}") from None
    return float(tau_s)


def track_mode(
    mode: str | None,
    scale: int = 1,
    direction: str = "tracks",
    window: int | None = None,
    window_scale: float = 0.0,
    full_view: bool | str = "auto",
):
    """``--track-refine``, ``--track-scale``, ``--track-direction``,
    ``--track-window``, ``--window-scale`` and ``--track-full-view`` -> the
    reconstructor's ``track_refine`` (``abot_edge.tracks.track_setting``;
    None for off)."""
    from abot_edge.tracks import WINDOW_FRAMES, track_setting

    window = WINDOW_FRAMES if window is None else check_track_window(window)
    scale, window_scale = check_track_scale(scale), check_window_scale(window_scale, window)
    return track_setting(mode, scale, direction, window, window_scale, full_view)


FULL_VIEW_CHOICES = {"auto": "auto", "on": True, "off": False}


def full_view_arg(v: str) -> bool | str:
    """``--track-full-view [auto|on|off]`` -> ``TrackConfig.full_view`` (True, False or "auto")."""
    if v not in FULL_VIEW_CHOICES:
        raise argparse.ArgumentTypeError(f"{v!r}: one of {', '.join(FULL_VIEW_CHOICES)}")
    return FULL_VIEW_CHOICES[v]


def step_smooth(v: float | None, default: float | str | None = None) -> float | str | None:
    """``--step-smooth`` as told (0: off), else ``default`` (``run``, ``demo``:
    "auto", the package's own ``step_smooth_s`` or ``stepfilter.DEFAULT_TAU_S``)."""
    if v is None:
        return default
    try:
        return check_step_smooth(v) or None
    except ValueError as e:
        raise InputError(f"--step-smooth {v}: {e}") from None


def _port_baud(spec: str) -> tuple[str, int]:
    """``/dev/ttyUSB0:921600`` -> (port, 921600); ``loop://`` -> (loop://, 115200)."""
    head, _, tail = spec.rpartition(":")
    if head and tail.isdigit():
        return head, int(tail)
    return spec, 115200


def focal_setting(value: str, source) -> tuple[float | None, str]:
    """``--focal`` -> (``StreamingReconstructor``'s ``focal_px``, where it came
    from: "camera" (the source's intrinsics), "given" or "model")."""
    if value == "model":
        return None, "model"
    if value == "auto":
        f = getattr(source, "focal_px", None)
        return (float(f), "camera") if f else (None, "model")
    try:
        f = float(value)
    except ValueError:
        raise AbotEdgeError(f"--focal {value!r}: auto, model or the camera's focal length in pixels") from None
    if not (f > 0 and f < 1e6):
        raise AbotEdgeError(f"--focal {value!r}: a focal length is a positive number of pixels")
    return f, "given"


FOCAL_DEFAULT = "auto"  # run --focal
FOCAL_HELP = (
    "the focal length (pixels of the frames) the track solve works at: auto (the source's intrinsics where it has "
    "them: dataset layouts, the simulator, a bag's CameraInfo, an OAK's calibration, --calib; else the model's), "
    "model (the focal the model's point map implies: ~70 deg whatever the camera), or a number"
)
WINDOW_SCALE_HELP = (
    "put metres into the step length from the model's depth: where the window depth holds, the ratio of the depth "
    "the tracked corners triangulate with the trajectory's own poses to the model's depth sets a gain on every "
    "step length, followed with this time constant (s); needs the step filter and --track-window > 0 "
    "(docs/evaluation.md)"
)
STEP_SMOOTH_HELP = (
    "time constant (s) of the step-length filter: each step keeps its direction, its length follows the "
    "filtered speed (abot_edge.stepfilter; 0: off; see models/MODEL_CARD.md)"
)
